"""numba kernels of the estimator; only @kernel code lives here (wrappers: attitude.py, velocity.py,
estimator.py). State is packed in a few float64 arrays, because every array argument costs
unboxing time on each call: `est` (layout E_*), the covariance `P` (7 x 7, the top-left n x n in
use) and the constant `params` (layout P_*).

Equations are the paper's (section IV), with H taken z-down (see filters/frames.py): the ground
distance obeys d_dot = -v_z, so the paper's +dt in A (15) and the +1 of C_dist (18) appear here
as -dt and -1.
"""

from __future__ import annotations

import math

import numpy as np

from filters.jit import kernel

# ---- est: the estimator's state
E_ROLL = 0
E_PITCH = 1
E_YAW_RATE = 2
E_ATT_INIT = 3
E_X = 4  # 7 entries: vx, vy, vz (H, m/s), d (m), bx, by, bz (accel offset in Q, m/s^2)
E_N = 11  # active states: 7 on the ground (19), 4 in flight (13)
E_GYRO_OFF = 12  # 3 entries, rad/s
E_GYRO_CAL = 15
E_ACC_OFF = 16  # 3 entries: offsets learned on the ground, applied in the 4-state form
E_WIN_SUM = 19  # 3
E_WIN_MIN = 22  # 3
E_WIN_MAX = 25  # 3
E_WIN_COUNT = 28
E_WIN_ACC_MIN = 29
E_WIN_ACC_MAX = 30
E_F = 31  # 3: bias-corrected specific force (5a), Q
E_W = 34  # 3: bias-corrected angular rate (5b), Q
E_WIN_TIME = 37  # s accumulated in the current gyro-offset window
E_STILL_S = 38  # s the gyro window has run without seeing motion (on the ground, motors off), else 0
E_SPARE_39 = 39  # unused
E_GAP_LONGEST = 40  # s, the longest IMU step seen beyond P_GAP_DT
E_CAL_SOURCE = 41  # gyro offset: 0 = initial setting only, 1 = learned here, 2 = restored from a saved state
E_SPARE_42 = 42  # unused
E_T = 43  # FC time of the last IMU sample, s (NaN before the first)
E_T_RX = 44  # local receive time of the last IMU sample, s
E_IMU_COUNT = 45
E_IMU_GAPS = 46  # steps outside (0, max_dt], and non-finite samples
E_WIN_RESTARTS = 47
E_GROUND_TIME = 48  # s spent in the on-ground form since entering it
E_R = 49  # 9: R_h_from_q of the current roll and pitch, row-major (kept by store_rotation)
E_GAP_RESETS = 58
E_BIAS_FLIGHT = 59  # 2: gyro offset (x, y, Q) learned from the tilt corrections, added to E_GYRO_OFF's
EST_SIZE = 61

# ---- params: constants
P_ACC_SCALE = 0  # 3
P_ACC_OFF = 3  # 3, m/s^2
P_TAU = 6  # s, complementary-filter time constant in flight (and on the ground while not still)
P_G = 7
P_SIGMA_ACC_XY = 8  # m/s^2, horizontal acceleration input noise
P_SIGMA_ACC_Z = 9  # m/s^2
P_SIGMA_D_RATE = 10  # m/s, ground-distance process noise (floor steps)
P_SIGMA_BIAS = 11  # m/s^2/sqrt(s), accelerometer-offset random walk
P_WIN_S = 12  # s, length of the gyro-offset average
P_WIN_GYRO_SPREAD = 13  # rad/s, peak-to-peak limit per axis while averaging
P_WIN_ACC_SPREAD = 14  # m/s^2, peak-to-peak limit of |a| while averaging
P_TAU_GROUND = 15  # s, time constant on the ground while still (static: trust the accelerometer more)
P_TRUST_LO = 16  # | |f| - g | / g up to which the accelerometer's tilt gets its full weight ...
P_TRUST_HI = 17  # ... falling linearly to none at this
P_MAX_DT = 18  # s, longest step integrated (a longer gap is integrated as this)
P_ZUPT_EVERY = 19  # IMU samples between zero-velocity pseudo-measurements on the ground
P_ZUPT_SIGMA = 20  # m/s
P_CLEARANCE = 21  # m, ground distance when landed
P_CLEARANCE_SIGMA = 22  # m
P_GAP_RESET = 23  # s: an IMU gap this long re-inflates the velocity and distance covariances ...
P_RESET_SIGMA_V = 24  # m/s ... to these
P_RESET_SIGMA_D = 25  # m
P_GAP_DT = 26  # s: a step longer than this is an IMU gap (counted)
P_STILL_S = 27  # s of stillness on the ground before P_TAU_GROUND applies
P_CORR_LIMIT = 28  # rad, largest tilt difference (10) - prediction that (11) acts on
P_BIAS_GAIN = 29  # 1/s^2: integral gain of the gyro offset learned from the tilt corrections (0: off)
P_BIAS_MAX = 30  # rad/s, bound of that offset per axis
PARAMS_SIZE = 31

# One buffer holds everything, so a per-sample call unboxes a single array; the scratch region
# spares the per-sample kernel its temporary allocations.
B_EST = 0
B_P = EST_SIZE
B_PARAMS = EST_SIZE + 49
B_SCRATCH = B_PARAMS + PARAMS_SIZE
SCRATCH_SIZE = 28  # M = E P, rows 0-3, of predict_in_place
BUFFER_SIZE = B_SCRATCH + SCRATCH_SIZE

WINDOW_ACCUMULATING = 0
WINDOW_RESTARTED = 1
WINDOW_COMPLETED = 2


@kernel
def correct_imu(est, params, ax, ay, az, gx, gy, gz):
    """(5a), (5b): a_bar = (a~ - b_ao) / b_as, w_bar = w~ - b_wo (gyro scale 1)."""
    est[E_F + 0] = (ax - params[P_ACC_OFF + 0]) / params[P_ACC_SCALE + 0]
    est[E_F + 1] = (ay - params[P_ACC_OFF + 1]) / params[P_ACC_SCALE + 1]
    est[E_F + 2] = (az - params[P_ACC_OFF + 2]) / params[P_ACC_SCALE + 2]
    est[E_W + 0] = gx - est[E_GYRO_OFF + 0] - est[E_BIAS_FLIGHT + 0]
    est[E_W + 1] = gy - est[E_GYRO_OFF + 1] - est[E_BIAS_FLIGHT + 1]
    est[E_W + 2] = gz - est[E_GYRO_OFF + 2]


@kernel
def reset_gyro_window(est):
    est[E_WIN_COUNT] = 0.0
    est[E_WIN_TIME] = 0.0
    for i in range(3):
        est[E_WIN_SUM + i] = 0.0
        est[E_WIN_MIN + i] = np.inf
        est[E_WIN_MAX + i] = -np.inf
    est[E_WIN_ACC_MIN] = np.inf
    est[E_WIN_ACC_MAX] = -np.inf


@kernel
def gyro_window_step(est, params, dt, ax, ay, az, gx, gy, gz):
    """Average raw gyro over tau_s (of sample time, whatever the rate) while still; restart on movement;
    never learn while moving."""
    g = (gx, gy, gz)
    for i in range(3):
        est[E_WIN_SUM + i] += g[i]
        est[E_WIN_MIN + i] = min(est[E_WIN_MIN + i], g[i])
        est[E_WIN_MAX + i] = max(est[E_WIN_MAX + i], g[i])
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    est[E_WIN_ACC_MIN] = min(est[E_WIN_ACC_MIN], norm)
    est[E_WIN_ACC_MAX] = max(est[E_WIN_ACC_MAX], norm)
    est[E_WIN_COUNT] += 1.0
    est[E_WIN_TIME] += dt
    moved = est[E_WIN_ACC_MAX] - est[E_WIN_ACC_MIN] > params[P_WIN_ACC_SPREAD]
    for i in range(3):
        if est[E_WIN_MAX + i] - est[E_WIN_MIN + i] > params[P_WIN_GYRO_SPREAD]:
            moved = True
    if moved:
        reset_gyro_window(est)
        return WINDOW_RESTARTED
    if est[E_WIN_TIME] >= params[P_WIN_S] * (1.0 - 1e-9) and est[E_WIN_COUNT] >= 2.0:  # sum of dt rounds
        for i in range(3):
            est[E_GYRO_OFF + i] = est[E_WIN_SUM + i] / est[E_WIN_COUNT]
        est[E_BIAS_FLIGHT + 0] = 0.0  # the window measured the whole offset
        est[E_BIAS_FLIGHT + 1] = 0.0
        est[E_GYRO_CAL] = 1.0
        est[E_CAL_SOURCE] = 1.0
        reset_gyro_window(est)
        return WINDOW_COMPLETED
    return WINDOW_ACCUMULATING


@kernel
def accel_trust(est, params):
    """Weight of the accelerometer's tilt: 1 while the specific force is within P_TRUST_LO g of g, none
    beyond P_TRUST_HI g, linear between. Far from g the vehicle accelerates (or is shaken): the
    accelerometer then does not point along gravity."""
    fx, fy, fz = est[E_F + 0], est[E_F + 1], est[E_F + 2]
    g = params[P_G]
    departure = abs(math.sqrt(fx * fx + fy * fy + fz * fz) - g) / g
    lo, hi = params[P_TRUST_LO], params[P_TRUST_HI]
    if departure <= lo:
        return 1.0
    if departure >= hi:
        return 0.0
    return (hi - departure) / (hi - lo)


@kernel
def complementary_step(est, params, dt):
    """(7)-(11): integrate D(eta) w_bar, blend with the accelerometer tilt (10).

    The blend is a time constant, not a per-sample gain: alpha = w dt / (tau + dt) for this step's dt,
    so the filter is the same at any IMU rate and across gaps. tau is P_TAU_GROUND on the ground
    while the vehicle has been still for P_STILL_S (the gyro offset is not learned yet in the first
    seconds; a slow filter would leave a tilt error the 7-state form learns as accelerometer offsets
    and carries into flight), else P_TAU. w = accel_trust: (10) assumes a_q = 0, so the reference is
    discounted while the specific force departs from g.
    """
    fx, fy, fz = est[E_F + 0], est[E_F + 1], est[E_F + 2]
    on_ground = est[E_N] == 7.0
    roll_acc = math.atan2(-fy, -fz)
    pitch_acc = math.atan2(fx, math.sqrt(fy * fy + fz * fz))
    if est[E_ATT_INIT] == 0.0:
        est[E_ROLL] = roll_acc
        est[E_PITCH] = pitch_acc
        est[E_ATT_INIT] = 1.0
        store_rotation(est)
    roll, pitch = est[E_ROLL], est[E_PITCH]
    # sin/cos of the current angles, from the cached rotation (R[1,1] = c_r, R[1,2] = -s_r, ...)
    sr, cr = -est[E_R + 5], est[E_R + 4]
    sp, cp = -est[E_R + 6], est[E_R + 0]
    tp = sp / cp
    wx, wy, wz = est[E_W + 0], est[E_W + 1], est[E_W + 2]
    roll_rate = wx + sr * tp * wy + cr * tp * wz
    pitch_rate = cr * wy - sr * wz
    est[E_YAW_RATE] = (sr * wy + cr * wz) / cp
    still = on_ground and est[E_STILL_S] >= params[P_STILL_S]
    tau = params[P_TAU_GROUND] if still else params[P_TAU]
    trust = accel_trust(est, params)
    gain = dt / (tau + dt) if dt > 0.0 else 0.0
    # (11) as a correction, limited to P_CORR_LIMIT: a short acceleration (a hand carrying the board,
    # a gust) moves the accelerometer's tilt far, and is zero-mean; a slow error is still corrected.
    limit = params[P_CORR_LIMIT]
    roll_pred, pitch_pred = roll + roll_rate * dt, pitch + pitch_rate * dt
    e_roll = trust * min(max(roll_acc - roll_pred, -limit), limit)
    e_pitch = trust * min(max(pitch_acc - pitch_pred, -limit), limit)
    est[E_ROLL] = roll_pred + gain * e_roll
    est[E_PITCH] = pitch_pred + gain * e_pitch
    # A slow integral of the same corrections is a gyro offset (x, y; about level, roll and pitch
    # errors are rotations about them): where the ground window never ran (started armed, restarted in
    # flight) or the offset has moved since, the tilt would otherwise lag it by offset x tau. In flight
    # only: on the ground the window learns it exactly, and a board moved by hand is mostly acceleration.
    if params[P_BIAS_GAIN] > 0.0 and dt > 0.0 and not on_ground:
        bound = params[P_BIAS_MAX]
        est[E_BIAS_FLIGHT + 0] = min(max(est[E_BIAS_FLIGHT + 0] - params[P_BIAS_GAIN] * e_roll * dt, -bound), bound)
        est[E_BIAS_FLIGHT + 1] = min(max(est[E_BIAS_FLIGHT + 1] - params[P_BIAS_GAIN] * e_pitch * dt, -bound), bound)
    store_rotation(est)


@kernel
def store_rotation(est):
    """Cache R_h_from_q = R_y(pitch) R_x(roll) of the current angles in est[E_R:E_R + 9]."""
    roll, pitch = est[E_ROLL], est[E_PITCH]
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    r = E_R
    est[r + 0] = cp
    est[r + 1] = sp * sr
    est[r + 2] = sp * cr
    est[r + 3] = 0.0
    est[r + 4] = cr
    est[r + 5] = -sr
    est[r + 6] = -sp
    est[r + 7] = cp * sr
    est[r + 8] = cp * cr


@kernel
def load_rotation(est, R):
    for i in range(3):
        for j in range(3):
            R[i, j] = est[E_R + 3 * i + j]


@kernel
def transition(est, params, dt, A, Bu, Qd, R):
    """A_k, B_k u_k and the process noise of (14)-(15), or of (19b)-(19c) when 7 states are active."""
    n = int(est[E_N])
    load_rotation(est, R)
    # In the 4-state form the offsets learned on the ground are applied as a fixed correction.
    fixed = 1.0 if n == 4 else 0.0
    f0 = est[E_F + 0] - fixed * est[E_ACC_OFF + 0]
    f1 = est[E_F + 1] - fixed * est[E_ACC_OFF + 1]
    f2 = est[E_F + 2] - fixed * est[E_ACC_OFF + 2]
    for i in range(n):
        for j in range(n):
            A[i, j] = 1.0 if i == j else 0.0
            Qd[i, j] = 0.0
    A[3, 2] = -dt  # d_dot = -v_z (H is z-down)
    g = params[P_G]
    for i in range(3):
        # B u = dt R (a_bar + R^T g_H) = dt (R a_bar + g_H), g_H = (0, 0, g)
        Bu[i] = dt * (R[i, 0] * f0 + R[i, 1] * f1 + R[i, 2] * f2 + (g if i == 2 else 0.0))
    Bu[3] = 0.0
    if n == 7:
        for i in range(3):
            for j in range(3):
                A[i, 4 + j] = -dt * R[i, j]
            Bu[4 + i] = 0.0
    sxy = params[P_SIGMA_ACC_XY] * dt
    sz = params[P_SIGMA_ACC_Z] * dt
    Qd[0, 0] = sxy * sxy
    Qd[1, 1] = sxy * sxy
    Qd[2, 2] = sz * sz
    sd = params[P_SIGMA_D_RATE] * dt
    Qd[3, 3] = sd * sd
    if n == 7:
        for i in range(4, 7):
            Qd[i, i] = params[P_SIGMA_BIAS] * params[P_SIGMA_BIAS] * dt


@kernel
def kf_predict(x, P, n, A, Bu, Qd, x_new, M):
    """(14): x = A x + B u; P = A P A^T + Q, over the first n states (x_new, M: n-sized scratch).

    A is the identity plus a few entries E (one for (15), ten for (19b)), so with M = E P:
    A P A^T = P + M + M^T + E M^T, which costs O(nnz(E) n) instead of O(n^3).
    """
    for i in range(n):
        x_new[i] = x[i] + Bu[i]
        for j in range(n):
            M[i, j] = 0.0
    for i in range(n):
        for j in range(n):
            e = A[i, j] - (1.0 if i == j else 0.0)
            if e != 0.0:
                x_new[i] += e * x[j]
                for c in range(n):
                    M[i, c] += e * P[j, c]
    for i in range(n):
        x[i] = x_new[i]
    # P + M + M^T + Q first, then E M^T (which reads M, not P).
    for i in range(n):
        for j in range(n):
            P[i, j] += M[i, j] + M[j, i] + Qd[i, j]
    for a in range(n):
        for c in range(n):
            e = A[a, c] - (1.0 if a == c else 0.0)
            if e != 0.0:
                for b in range(n):
                    P[a, b] += e * M[b, c]


@kernel
def invert_small(S, m, S_inv):
    """Gauss-Jordan inverse of an m x m SPD matrix (m <= 4); False if singular."""
    M = np.empty((m, 2 * m))
    for i in range(m):
        for j in range(m):
            M[i, j] = S[i, j]
            M[i, m + j] = 1.0 if i == j else 0.0
    for col in range(m):
        pivot = col
        for r in range(col + 1, m):
            if abs(M[r, col]) > abs(M[pivot, col]):
                pivot = r
        if abs(M[pivot, col]) < 1e-300:
            return False
        if pivot != col:
            for j in range(2 * m):
                tmp = M[col, j]
                M[col, j] = M[pivot, j]
                M[pivot, j] = tmp
        inv_p = 1.0 / M[col, col]
        for j in range(2 * m):
            M[col, j] *= inv_p
        for r in range(m):
            if r != col:
                factor = M[r, col]
                if factor != 0.0:
                    for j in range(2 * m):
                        M[r, j] -= factor * M[col, j]
    for i in range(m):
        for j in range(m):
            S_inv[i, j] = M[i, m + j]
    return True


@kernel
def mat_mul(A, B, out):
    """out = A @ B (explicit loops: numba's np.dot would need SciPy's BLAS)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc


@kernel
def mat_mul_bt(A, B, out):
    """out = A @ B^T."""
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[i, k] * B[j, k]
            out[i, j] = acc


@kernel
def kf_update(x, P, n, z, H, Rm, m, gate):
    """Joseph-form update with chi-square gating; returns the NIS, negated when rejected.

    y = z - H x, S = H P H^T + R, K = P H^T S^-1; x += K y;
    P = (I - K H) P (I - K H)^T + K R K^T. gate <= 0 disables gating.
    """
    Pn = P[:n, :n]
    y = np.empty(m)
    for i in range(m):
        acc = z[i]
        for j in range(n):
            acc -= H[i, j] * x[j]
        y[i] = acc
    PHt = np.empty((n, m))
    mat_mul_bt(Pn, H, PHt)
    S = np.empty((m, m))
    mat_mul(H, PHt, S)
    for i in range(m):
        for j in range(m):
            S[i, j] += Rm[i, j]
    S_inv = np.empty((m, m))
    if not invert_small(S, m, S_inv):
        return -np.inf
    nis = 0.0
    for i in range(m):
        for j in range(m):
            nis += y[i] * S_inv[i, j] * y[j]
    if gate > 0.0 and nis > gate:
        return -nis
    K = np.empty((n, m))
    mat_mul(PHt, S_inv, K)
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += K[i, j] * y[j]
        x[i] += acc
    IKH = np.empty((n, n))
    mat_mul(K, H, IKH)
    for i in range(n):
        for j in range(n):
            IKH[i, j] = (1.0 if i == j else 0.0) - IKH[i, j]
    T = np.empty((n, n))
    mat_mul(IKH, Pn, T)
    joseph = np.empty((n, n))
    mat_mul_bt(T, IKH, joseph)
    KR = np.empty((n, m))
    mat_mul(K, Rm, KR)
    noise = np.empty((n, n))
    mat_mul_bt(KR, K, noise)
    # Symmetrise: rounding must not let P drift asymmetric over millions of updates.
    for i in range(n):
        for j in range(n):
            Pn[i, j] = 0.5 * (joseph[i, j] + noise[i, j] + joseph[j, i] + noise[j, i])
    return nis


@kernel
def predict_in_place(buf, params, dt):
    """(14) with the A, B u and Q of `transition`, exploiting their structure, on the flat buffer.

    Same mathematics as transition() + kf_predict() (a test holds them equal), without building A
    or creating array views: A = I + E with E[3, 2] = -dt and, in the 7-state form,
    E[i, 4 + j] = -dt R[i, j]; with M = E P, P' = P + M + M^T + E M^T + Q. M has rows 0-3 only and
    lives in the scratch region.
    """
    n = int(buf[E_N])
    r = E_R
    x = E_X
    p = B_P
    m = B_SCRATCH
    fixed = 1.0 if n == 4 else 0.0
    f0 = buf[E_F + 0] - fixed * buf[E_ACC_OFF + 0]
    f1 = buf[E_F + 1] - fixed * buf[E_ACC_OFF + 1]
    f2 = buf[E_F + 2] - fixed * buf[E_ACC_OFF + 2]
    g = params[P_G]
    # M = E P (rows 0..3), before P changes
    for c in range(n):
        buf[m + 21 + c] = -dt * buf[p + 14 + c]  # row 3: -dt P[2, c]
        for i in range(3):
            acc = 0.0
            if n == 7:
                for j in range(3):
                    acc += buf[r + 3 * i + j] * buf[p + 7 * (4 + j) + c]
            buf[m + 7 * i + c] = -dt * acc
    # state: x' = x + B u + E x
    vz = buf[x + 2]
    for i in range(3):
        acc = buf[r + 3 * i] * f0 + buf[r + 3 * i + 1] * f1 + buf[r + 3 * i + 2] * f2 + (g if i == 2 else 0.0)
        if n == 7:
            for j in range(3):
                acc -= buf[r + 3 * i + j] * buf[x + 4 + j]
        buf[x + i] += dt * acc
    buf[x + 3] -= dt * vz
    # P + M + M^T
    for a in range(n):
        for b in range(n):
            extra = 0.0
            if a < 4:
                extra += buf[m + 7 * a + b]
            if b < 4:
                extra += buf[m + 7 * b + a]
            buf[p + 7 * a + b] += extra
    # + E M^T (only columns b < 4 are nonzero) + Q
    for b in range(4):
        buf[p + 7 * 3 + b] += -dt * buf[m + 7 * b + 2]
        if n == 7:
            for a in range(3):
                acc = 0.0
                for j in range(3):
                    acc += buf[r + 3 * a + j] * buf[m + 7 * b + 4 + j]
                buf[p + 7 * a + b] -= dt * acc
    sxy = params[P_SIGMA_ACC_XY] * dt
    sz = params[P_SIGMA_ACC_Z] * dt
    sd = params[P_SIGMA_D_RATE] * dt
    buf[p + 0] += sxy * sxy
    buf[p + 8] += sxy * sxy
    buf[p + 16] += sz * sz
    buf[p + 24] += sd * sd
    if n == 7:
        qb = params[P_SIGMA_BIAS] * params[P_SIGMA_BIAS] * dt
        for i in range(4, 7):
            buf[p + 8 * i] += qb


@kernel
def reinflate(buf, state, sigma):
    """Forget what the filter knows of one state: its covariance row and column zeroed, variance sigma^2."""
    for j in range(7):
        buf[B_P + 7 * state + j] = 0.0
        buf[B_P + 7 * j + state] = 0.0
    buf[B_P + 8 * state] = sigma * sigma


@kernel
def imu_sample(buf, t_s, t_rx_s, ax, ay, az, gx, gy, gz, motors_off):
    """One IMU sample: dt from the FC clock and validity, (5) bias correction, the gyro-offset
    window (on the ground, motors off), (7)-(11) attitude, (14) predict, and on the ground the
    zero-velocity pseudo-measurement every P_ZUPT_EVERY samples.

    A step longer than P_GAP_DT is a gap (counted): it is still integrated whole, at the new sample's
    rates, up to P_MAX_DT (a rotation through a gap is kept, not cut to one nominal step); beyond
    P_GAP_RESET the velocity and distance covariances are re-inflated. A step of zero or backwards
    (a repeated or reset clock) integrates nothing and is counted.
    """
    est = buf  # B_EST = 0: the est indices address the buffer directly, no view needed
    params = buf[B_PARAMS:B_SCRATCH]
    if not math.isfinite(ax + ay + az + gx + gy + gz):
        est[E_IMU_GAPS] += 1.0
        return
    last = est[E_T]
    if math.isnan(last):
        dt = 0.0
    else:
        dt = t_s - last
        if dt <= 0.0:
            est[E_IMU_GAPS] += 1.0
            dt = 0.0
        elif dt > params[P_GAP_DT]:
            est[E_IMU_GAPS] += 1.0
            est[E_GAP_LONGEST] = max(est[E_GAP_LONGEST], dt)
            if dt > params[P_GAP_RESET]:
                # The prediction across a stalled link is meaningless: let flow and sonar re-anchor it.
                for i in range(4):
                    reinflate(buf, i, params[P_RESET_SIGMA_V] if i < 3 else params[P_RESET_SIGMA_D])
                est[E_GAP_RESETS] += 1.0
            dt = min(dt, params[P_MAX_DT])
    est[E_T] = t_s
    est[E_T_RX] = t_rx_s
    on_ground = est[E_N] == 7.0
    if on_ground and motors_off:
        if gyro_window_step(est, params, dt, ax, ay, az, gx, gy, gz) == WINDOW_RESTARTED:
            est[E_WIN_RESTARTS] += 1.0
            est[E_STILL_S] = 0.0
        else:
            est[E_STILL_S] += dt
    else:
        est[E_STILL_S] = 0.0
    correct_imu(est, params, ax, ay, az, gx, gy, gz)
    complementary_step(est, params, dt)
    predict_in_place(buf, params, dt)
    est[E_IMU_COUNT] += 1.0
    if on_ground:
        est[E_GROUND_TIME] += dt
        if est[E_IMU_COUNT] % params[P_ZUPT_EVERY] == 0.0:
            P = buf[B_P:B_PARAMS].reshape((7, 7))
            zero_velocity_update(est, P, params[P_ZUPT_SIGMA], params[P_CLEARANCE], params[P_CLEARANCE_SIGMA])


@kernel
def flow_update(est, P, rate_x, rate_y, sigma_v, gate):
    """(16)-(17): body velocity from the flow rate and the *estimated* distance, against R^T v_H.

    rate_x, rate_y: rotation-compensated translational flow converted to v_q / range (1/s).
    The range along the sensor axis is d_hat / (cos roll cos pitch). The model uses the first two
    rows of R_h_from_q^T (v_q = R^T v_h), which is the paper's C_flow = [I 0] in level flight.
    """
    n = int(est[E_N])
    d_hat = est[E_X + 3]
    if d_hat <= 0.0:
        return -np.inf
    range_hat = d_hat / est[E_R + 8]  # R[2, 2] = cos(roll) cos(pitch)
    R = np.empty((3, 3))
    load_rotation(est, R)
    z = np.empty(2)
    z[0] = rate_x * range_hat
    z[1] = rate_y * range_hat
    H = np.zeros((2, n))
    for i in range(2):
        for j in range(3):
            H[i, j] = R[j, i]
    Rm = np.zeros((2, 2))
    Rm[0, 0] = sigma_v * sigma_v
    Rm[1, 1] = sigma_v * sigma_v
    return kf_update(est[E_X:E_X + 7], P, n, z, H, Rm, 2, gate)


@kernel
def range_update(est, P, range_m, age_s, sigma_d, gate):
    """(18): a sonar distance (tilt-corrected to the vertical) taken age_s before the state's time.

    The reading is of d(t - age) = d(t) + v_z age (d_dot = -v_z), so H = [0, 0, age, 1]: an old
    reading is not applied as current (at 0.5 m/s of climb, 87 ms are 4 cm). No rate is derived from
    successive readings: it is made of the same readings as the distances, so the filter would count
    their noise twice (v_z with sonar was worse than the IMU alone).
    """
    n = int(est[E_N])
    z = np.empty(1)
    H = np.zeros((1, n))
    Rm = np.zeros((1, 1))
    z[0] = range_m * est[E_R + 8]  # cos(roll) cos(pitch)
    H[0, 2] = age_s
    H[0, 3] = 1.0
    Rm[0, 0] = sigma_d * sigma_d
    return kf_update(est[E_X:E_X + 7], P, n, z, H, Rm, 1, gate)


@kernel
def zero_velocity_update(est, P, sigma_v, d_ground, sigma_d):
    """On the ground (19): zero flow velocity, zero distance rate, known distance."""
    n = int(est[E_N])
    z = np.zeros(4)
    z[3] = d_ground
    H = np.zeros((4, n))
    for i in range(4):
        H[i, i] = 1.0
    Rm = np.zeros((4, 4))
    for i in range(3):
        Rm[i, i] = sigma_v * sigma_v
    Rm[3, 3] = sigma_d * sigma_d
    return kf_update(est[E_X:E_X + 7], P, n, z, H, Rm, 4, 0.0)


# ---- batch output columns (imu_batch)
O_ROLL, O_PITCH, O_YAW_RATE, O_VX, O_VY, O_VZ, O_D = range(7)
OUT_SIZE = 7


@kernel
def imu_batch(buf, t_s, accel, gyro, motors_off, out):
    """imu_sample over rows of (t_s, accel, gyro), one kernel loop (log replay, tests); out row i is the
    state after sample i (O_* columns). Receive time = sample time."""
    for i in range(t_s.shape[0]):
        imu_sample(buf, t_s[i], t_s[i], accel[i, 0], accel[i, 1], accel[i, 2], gyro[i, 0], gyro[i, 1], gyro[i, 2],
                   motors_off)
        out[i, O_ROLL] = buf[E_ROLL]
        out[i, O_PITCH] = buf[E_PITCH]
        out[i, O_YAW_RATE] = buf[E_YAW_RATE]
        for j in range(4):
            out[i, O_VX + j] = buf[E_X + j]
