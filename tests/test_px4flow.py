"""PX4Flow: flow conversions, the MAVLink codec's rules, and the link over a pty with the emulator."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companiond.clock import SystemClock
from drivers.px4flow.codec import PX4FLOW_COMPID, PX4FLOW_SYSID, Px4FlowDecoder
from drivers.px4flow.flow import MOUNT_YAWS_DEG, body_flow_rates, sensor_flow_from_body
from drivers.px4flow.link import Px4FlowLink, Px4FlowLinkSettings, Px4FlowLost, Px4FlowPortError
from sim.motion import AtRest, Playback
from sim.pty_port import PtyPort
from sim.px4flow_model import Px4FlowErrors, Px4FlowModel
from sim.trajectory import teleoperated


def encoder(sysid: int = PX4FLOW_SYSID, compid: int = PX4FLOW_COMPID) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def rad(mav, t_us=20_000, dt_us=20_000, ix=0.0, iy=0.0, gx=0.0, gy=0.0, quality=200, age_us=5000, distance=1.0):
    message = mavlink.MAVLink_optical_flow_rad_message(t_us, 0, dt_us, ix, iy, gx, gy, 0.0, 3500, quality, age_us,
                                                       distance)
    return message.pack(mav, force_mavlink1=True)


# ---------------------------------------------------------------- conversions


@pytest.mark.parametrize("mount", MOUNT_YAWS_DEG)
def test_body_and_sensor_flow_are_inverse_for_every_mounting(mount):
    fx, fy = sensor_flow_from_body(0.3, -0.7, mount)
    rates = body_flow_rates(fx * 0.02, fy * 0.02, 0.0, 0.0, 20_000, mount)
    assert rates == pytest.approx((0.3, -0.7))


def test_px4_convention_forward_motion_is_positive_integrated_y():
    # vx = (integrated_y - integrated_ygyro) / dt * range (facts.md)
    assert body_flow_rates(0.0, 0.01, 0.0, 0.0, 20_000) == pytest.approx((0.5, 0.0))
    assert body_flow_rates(0.01, 0.0, 0.0, 0.0, 20_000) == pytest.approx((0.0, -0.5))


def test_rotation_is_compensated_once():
    rotating = body_flow_rates(0.004, 0.002, 0.004, 0.002, 20_000)
    assert rotating == pytest.approx((0.0, 0.0))
    # firmware already compensated: integrated_x/y are translation only, the gyro is not subtracted again
    assert body_flow_rates(0.0, 0.01, 0.004, 0.002, 20_000, sensor_compensates=True) == pytest.approx((0.5, 0.0))


def test_no_integration_time_means_no_data_and_bad_mount_is_refused():
    assert body_flow_rates(0.1, 0.1, 0.0, 0.0, 0) is None
    with pytest.raises(ValueError, match="mount_yaw_deg"):
        body_flow_rates(0.1, 0.1, 0.0, 0.0, 20_000, mount_yaw_deg=45)


# ---------------------------------------------------------------- codec


def test_rad_message_becomes_a_sample_with_the_sonar_reading():
    decoder = Px4FlowDecoder()
    (sample,) = decoder.receive_data(rad(encoder(), iy=0.01, distance=1.25), 3.0)
    assert sample.source == "optical_flow_rad" and sample.t_rx_s == 3.0
    assert sample.rate_q_per_s == pytest.approx((0.5, 0.0))
    assert sample.range_m == pytest.approx(1.25) and sample.range_t_sensor_us == 15_000 and sample.range_is_new


def test_invalid_sonar_and_empty_windows_follow_the_px4flow_rules():
    mav = encoder()
    decoder = Px4FlowDecoder()
    samples = decoder.receive_data(rad(mav, distance=0.0) + rad(mav, t_us=40_000, dt_us=0, quality=0), 0.0)
    assert samples[0].range_m is None and not samples[0].range_is_new
    assert samples[1].rate_q_per_s is None and decoder.stats.no_data_windows == 1


def test_a_repeated_sonar_reading_is_not_new():
    mav = encoder()
    decoder = Px4FlowDecoder()
    first = decoder.receive_data(rad(mav, t_us=100_000, age_us=10_000), 0.0)[0]
    again = decoder.receive_data(rad(mav, t_us=120_000, age_us=30_000), 0.02)[0]  # same reading at 90 ms
    fresh = decoder.receive_data(rad(mav, t_us=200_000, age_us=10_000), 0.1)[0]
    assert (first.range_is_new, again.range_is_new, fresh.range_is_new) == (True, False, True)


def test_optical_flow_is_a_fallback_only():
    mav = encoder()
    flow = mavlink.MAVLink_optical_flow_message(10_000, 0, 5, 3, 0.25, -0.5, 180, 1.0).pack(mav, force_mavlink1=True)
    decoder = Px4FlowDecoder(rad_timeout_s=0.5)
    assert decoder.receive_data(rad(mav) + flow, 1.0)[1:] == []
    assert decoder.stats.flow_messages_ignored == 1
    (sample,) = decoder.receive_data(flow, 2.0)  # no OPTICAL_FLOW_RAD for 1 s: the fallback is used
    assert sample.source == "optical_flow" and sample.rate_q_per_s == pytest.approx((0.25, -0.5))


def test_foreign_systems_are_ignored_and_non_finite_values_rejected():
    decoder = Px4FlowDecoder()
    assert decoder.receive_data(rad(encoder(sysid=1, compid=1)), 0.0) == []
    assert decoder.receive_data(rad(encoder(), ix=math.nan), 0.0) == []
    assert decoder.stats.foreign_messages == 1 and decoder.stats.invalid_values == 1


def test_garbage_between_messages_is_counted_and_every_message_survives():
    mav = encoder()
    stream = b""
    for i in range(20):
        stream += rad(mav, t_us=(i + 1) * 20_000) + bytes(range(i % 7 + 3))
    decoder = Px4FlowDecoder()
    samples = []
    for offset in range(0, len(stream), 13):
        samples += decoder.receive_data(stream[offset:offset + 13], 0.0)
    assert len(samples) == 20
    assert decoder.stats_dict()["parse_errors"] + decoder.stats_dict()["mavlink_receive_errors"] > 0


def test_a_false_start_byte_costs_nothing_and_is_counted():
    """A false 0xFE announcing a length that covers the real frame behind it: that frame is recovered.

    pymavlink's parser skipped the whole announced length on the bad CRC and lost the frame; the
    framer drops one byte and hunts on (drivers/px4flow/mavlink_framing.py).
    """
    mav = encoder()
    decoder = Px4FlowDecoder()
    samples = decoder.receive_data(b"\xfe\x13" + rad(mav, t_us=20_000) + rad(mav, t_us=40_000) * 3, 0.0)
    assert [s.t_sensor_us for s in samples] == [20_000, 40_000, 40_000, 40_000]
    stats = decoder.stats_dict()
    assert stats["crc_errors"] == 1 and stats["bytes_discarded"] == 2  # exactly the two false bytes
    assert stats["parse_errors"] == 1 and stats["mavlink_receive_errors"] >= 1


def test_v2_frames_signed_frames_and_truncated_payloads_decode_like_v1():
    mav = encoder()
    message = mavlink.MAVLink_optical_flow_rad_message(60_000, 0, 20_000, 0.0, 0.01, 0.0, 0.0, 0.0, 0, 0, 0, 1.5)
    v1 = message.pack(mav, force_mavlink1=True)
    v2 = message.pack(mav)
    assert v2[1] == 40 < v1[1] == 44  # payload length: trailing zeros (temperature, sensor_id, quality) truncated
    signer = encoder()
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(range(32)), True
    signed = message.pack(signer)
    decoder = Px4FlowDecoder()
    first, second, third = decoder.receive_data(v1 + v2 + signed, 0.0)
    assert first.rate_q_per_s == second.rate_q_per_s == third.rate_q_per_s == pytest.approx((0.5, 0.0))
    assert (first.quality, first.range_m) == (second.quality, second.range_m) == (third.quality, third.range_m)
    assert decoder.stats_dict()["signed_frames"] == 1 and decoder.stats_dict()["frames_v2"] == 2


def test_stats_dict_keeps_its_keys():
    stats = Px4FlowDecoder().stats_dict()
    for key in ("rad_messages", "flow_messages", "heartbeats", "foreign_messages", "parse_errors", "invalid_values",
                "no_data_windows", "mavlink_receive_errors", "crc_errors", "resyncs", "bytes_discarded"):
        assert stats[key] == 0, key


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=400))
def test_property_garbage_never_raises(garbage):
    decoder = Px4FlowDecoder()
    decoder.receive_data(garbage, 0.0)
    decoder.receive_data(rad(encoder()), 0.0)  # and the decoder still works after it


# ---------------------------------------------------------------- sensor model


def test_sensor_model_is_seeded_and_deterministic():
    truth = teleoperated()
    a = [Px4FlowModel(Playback(truth), seed=3).window(10.0, 10.02, 10.0) for _ in range(2)]
    assert a[0] == a[1]
    b = Px4FlowModel(Playback(truth), seed=4).window(10.0, 10.02, 10.0)
    assert b != a[0]


def test_sensor_model_measures_the_true_velocity():
    truth = teleoperated()
    model = Px4FlowModel(Playback(truth), Px4FlowErrors(pixel_noise_px=0.0, gyro_noise_radps=0.0,
                                                        gyro_offset_radps=(0, 0, 0), dropout_probability=0.0))
    window = model.window(10.0, 10.02)
    rates = body_flow_rates(window.integrated_x, window.integrated_y, window.integrated_xgyro,
                            window.integrated_ygyro, window.integration_time_us)
    i = truth.index_at(10.01)
    assert rates[0] * truth.height_m[i] == pytest.approx(truth.velocity_h_mps[i][0], abs=0.005)
    assert rates[1] * truth.height_m[i] == pytest.approx(truth.velocity_h_mps[i][1], abs=0.005)


def test_sonar_on_the_ground_is_invalid():
    assert Px4FlowModel(AtRest(), Px4FlowErrors(sonar_outlier_probability=0.0)).sonar(0.0) == 0.0  # 8 cm < 12 cm


# ---------------------------------------------------------------- link over a pty


def test_link_against_the_emulator_process(tmp_path):
    link_path = str(tmp_path / "px4flow")
    process = subprocess.Popen([sys.executable, "-m", "sim", "devices", "--px4flow-link", link_path,
                                "--motion", "hover", "--px4flow-rate-hz", "50"], stdout=subprocess.PIPE, text=True)
    try:
        assert json.loads(process.stdout.readline())["event"] == "ready"

        async def main():
            samples = []
            async with Px4FlowLink(Px4FlowLinkSettings(port=link_path), SystemClock()) as link:
                link.add_listener(samples.append)
                await asyncio.sleep(1.5)
                return samples, link.stats()

        samples, stats = asyncio.run(main())
    finally:
        process.terminate()
        process.wait(5)
    assert 60 <= len(samples) <= 80  # 50 Hz for 1.5 s
    assert stats["rad_messages"] == len(samples) and stats["heartbeats"] >= 1 and stats["gaps"] == 0
    assert all(s.range_m is None for s in samples)  # hover profile: still on the ground for 3 s


def test_link_with_garbage_and_silence():
    port = PtyPort()
    mav = encoder()

    async def main():
        samples = []
        async with Px4FlowLink(Px4FlowLinkSettings(port=port.path, stale_timeout_s=0.3), SystemClock()) as link:
            link.add_listener(samples.append)
            watcher = asyncio.create_task(link.run())
            for i in range(10):
                # garbage with a false start byte: it costs no message (test_a_false_start_byte_costs_nothing)
                port.write(b"\x00\xfe\x13garbage" + rad(mav, t_us=(i + 1) * 20_000, distance=0.0 if i % 2 else 1.0))
                await asyncio.sleep(0.02)
            with pytest.raises(Px4FlowLost, match="no flow message"):
                await asyncio.wait_for(watcher, 2.0)
            return samples, link.stats()

    try:
        samples, stats = asyncio.run(main())
    finally:
        port.close()
    assert len(samples) == 10
    assert sum(s.range_m is None for s in samples) == 5
    assert stats["parse_errors"] + stats["mavlink_receive_errors"] >= 1


def test_missing_port_is_a_local_error(tmp_path):
    async def main():
        async with Px4FlowLink(Px4FlowLinkSettings(port=str(tmp_path / "ttyACM9")), SystemClock()):
            pass

    with pytest.raises(Px4FlowPortError, match="ttyACM9"):
        asyncio.run(main())
