"""`companiond bench` prints one JSON object with the documented keys; unknown groups are refused."""

from __future__ import annotations

import json
import subprocess
import sys


def test_fc_group_prints_its_figures_as_json():
    result = subprocess.run([sys.executable, "-m", "companiond", "bench", "--json", "--only", "fc"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert set(figures) == {"fc_decode_frames_per_s", "pymavlink_decode_msgs_per_s", "fc_decode_vs_pymavlink"}
    assert figures["fc_decode_frames_per_s"] > 0 and figures["pymavlink_decode_msgs_per_s"] > 0
    ratio = figures["fc_decode_frames_per_s"] / figures["pymavlink_decode_msgs_per_s"]
    assert abs(figures["fc_decode_vs_pymavlink"] - ratio) < 1e-9 * ratio


def test_unknown_group_is_refused():
    result = subprocess.run([sys.executable, "-m", "companiond", "bench", "--only", "gpu"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "invalid choice: 'gpu'" in result.stderr and "px4flow" in result.stderr


def test_estimator_group_reports_accuracy_and_speed_keys():
    result = subprocess.run([sys.executable, "-m", "companiond", "bench", "--json", "--only", "estimator"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for axis in "xyz":
        assert f"velocity_error_mean_{axis}" in figures and f"velocity_error_std_{axis}" in figures
    for key in ("attitude_error_rms_deg", "estimator_step_us", "filterpy_step_us", "estimator_vs_filterpy"):
        assert figures[key] > 0
    assert abs(figures["estimator_vs_filterpy"] - figures["filterpy_step_us"] / figures["estimator_step_us"]) < 1e-9


def test_occupancy_group_reports_its_keys():
    result = subprocess.run([sys.executable, "-m", "companiond", "bench", "--json", "--only", "occupancy"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in ("bof_frame_ms_qvga", "bof_frame_ms_vga", "bof_numpy_ms_qvga", "octomap_insert_ms_qvga", "avoid_ms",
                "avoid_max_ms_cluttered", "bof_vs_numpy", "bof_vs_octomap", "render_ms_qvga_60_boxes",
                "render_vs_numpy"):
        assert figures[key] > 0, key
    assert figures["bof_vs_numpy"] == figures["bof_numpy_ms_qvga"] / figures["bof_frame_ms_qvga"]
    assert figures["bof_state_kib"] < 1024


def test_px4flow_group_reports_its_keys_and_the_ratio_of_the_same_run():
    result = subprocess.run([sys.executable, "-m", "companiond", "bench", "--json", "--only", "px4flow"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["px4flow_decode_msgs_per_s"] > 0 and figures["pymavlink_parse_msgs_per_s"] > 0
    ratio = figures["px4flow_decode_msgs_per_s"] / figures["pymavlink_parse_msgs_per_s"]
    assert abs(figures["px4flow_decode_vs_pymavlink"] - ratio) < 1e-9 * ratio
