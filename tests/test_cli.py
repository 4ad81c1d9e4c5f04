"""The command line: help for every job, decode's output contract and exit codes."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

import cli
from devices.registry import KINDS
from sim.streams import stream_path
from tests.conftest import ROOT, STREAMS


def run(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("job", sorted(cli.JOBS))
def test_every_job_has_help_with_an_example(job, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([job, "--help"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0
    assert "example:" in out and f"cli.py {job}" in out


def test_top_level_help_lists_every_job():
    out = subprocess.run([sys.executable, "cli.py", "--help"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for job in cli.JOBS:
        assert job in out


@pytest.mark.parametrize("kind_name", sorted(KINDS))
def test_decode_prints_one_json_object_per_line_and_a_summary_last_on_stderr(kind_name, capsys):
    path = stream_path(STREAMS, KINDS[kind_name])
    code, out, err = run(["decode", "--device", kind_name, str(path)], capsys)
    assert code == 0
    lines = [json.loads(line) for line in out.splitlines()]
    summary = json.loads(err.strip().splitlines()[-1])
    assert set(summary) >= {"samples", "errors", "gaps"}
    assert summary["samples"] > 0 and summary["errors"] == {} and summary["gaps"] == 0
    assert all("t" in line and "seq" in line for line in lines)
    assert len(lines) == summary["samples"] + summary["messages"]


@pytest.mark.parametrize("kind_name", sorted(KINDS))
def test_decode_of_a_corrupted_stream_exits_0_and_counts_the_errors(kind_name, capsys):
    path = stream_path(STREAMS, KINDS[kind_name], corrupt=True)
    code, out, err = run(["decode", "--device", kind_name, str(path)], capsys)
    summary = json.loads(err.strip().splitlines()[-1])
    assert code == 0
    assert summary["samples"] > 0
    assert sum(summary["errors"].values()) + summary["gaps"] > 0


def test_xbus_lines_carry_the_named_data_ids(capsys):
    code, out, _ = run(["decode", "--device", "xbus", str(stream_path(STREAMS, KINDS["xbus"]))], capsys)
    first = json.loads(out.splitlines()[0])
    for key in ("t", "seq", "packet_counter", "sample_time_fine", "quaternion", "acceleration", "rate_of_turn", "magnetic_field"):
        assert key in first
    assert len(first["quaternion"]) == 4


def test_mvn_pose_lines_carry_segments_with_metre_positions_and_quaternions(capsys):
    code, out, _ = run(["decode", "--device", "xsens-mvn", str(stream_path(STREAMS, KINDS["xsens-mvn"]))], capsys)
    poses = [json.loads(line) for line in out.splitlines() if json.loads(line).get("type") == "02"]
    assert poses
    pelvis = poses[0]["segments"]["Pelvis"]
    assert 0.3 < pelvis["position"][2] < 1.2  # metres, not centimetres
    assert len(pelvis["quaternion"]) == 4 and {"character", "seq", "t"} <= set(poses[0])


def test_unknown_kind_exits_2_with_one_sentence(capsys):
    code, _, err = run(["decode", "--device", "nokia", str(stream_path(STREAMS, KINDS["xbus"]))], capsys)
    assert code == 2 and "unknown device kind 'nokia'" in err and len(err.strip().splitlines()) == 1


def test_unreadable_file_exits_2_with_one_sentence(tmp_path, capsys):
    code, _, err = run(["decode", "--device", "xbus", str(tmp_path / "missing.bin")], capsys)
    assert code == 2 and "missing.bin" in err and len(err.strip().splitlines()) == 1


def test_option_for_another_kind_is_refused(capsys):
    code, _, err = run(["decode", "--device", "xbus", "--position-unit", "m", str(stream_path(STREAMS, KINDS["xbus"]))], capsys)
    assert code == 2 and "xsens-mvn" in err


def test_a_pcap_given_for_a_serial_kind_is_refused(capsys):
    code, _, err = run(["decode", "--device", "xbus", str(stream_path(STREAMS, KINDS["xsens-mvn"]))], capsys)
    assert code == 2 and "serial" in err


def test_convert_mvnx_to_bvh_on_the_mvn_rig_reproduces_mvns_own_export(real_data, tmp_path, capsys):
    import numpy as np

    from core.rotations import quat_angle_between
    from ingest.bvh import read_bvh

    out = tmp_path / "take.bvh"
    assert cli.main(["convert", str(real_data / "xsens_upperbody_take.mvnx"), str(out), "--rig", "mvn"]) == 0
    ours, mvn = read_bvh(out), read_bvh(real_data / "xsens_upperbody_take.bvh")
    assert [j.name for j in ours.joints] == [j.name for j in mvn.joints]
    assert [j.channels for j in ours.joints] == [j.channels for j in mvn.joints]
    np.testing.assert_allclose([j.offset for j in ours.joints], [j.offset for j in mvn.joints], atol=0.1)  # cm: 1 mm
    assert ours.motion.shape == mvn.motion.shape
    angles = np.degrees(quat_angle_between(ours.local_quaternions(), mvn.local_quaternions()))
    assert angles.max() < 5.0  # the README's loosest tolerance (left arm); tests/test_mvn_rig.py holds each joint to its own


def test_rig_is_refused_for_outputs_other_than_bvh(tmp_path, capsys):
    code = cli.main(["convert", "a.mcap", str(tmp_path / "b.npz"), "--rig", "mvn"])
    assert code == 2 and "--rig" in capsys.readouterr().err
