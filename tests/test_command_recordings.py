"""Each solver command leaves a Rerun recording that loads back with the expected entities."""

from pathlib import Path

from warp_softarm.cli import main
from warp_softarm.recording import read_recording

ROOT = Path(__file__).resolve().parents[1]


def test_reach_and_grasp_recordings(tmp_path):
    assert main(["reach", "--preset", "paper-test2", "--out", str(tmp_path / "r"), "--no-figures"]) == 0
    ent = read_recording(tmp_path / "r" / "recording.rrd")
    assert {"world/paper-test2/arm/controlled", "world/paper-test2/arm/uncontrolled",
            "world/paper-test2/target", "curvature/paper-test2"} <= set(ent)
    assert main(["grasp", "--preset", "paper-test5", "--out", str(tmp_path / "g"), "--no-figures"]) == 0
    ent = read_recording(tmp_path / "g" / "recording.rrd")
    assert "world/paper-test5/object" in ent and "curvature/paper-test5" in ent


def test_simulate_recording_has_frames_and_energies(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('nodes = 12\nT = 0.2\ndt = 0.01\n[control]\nu = "0.5"\n[batch]\ncopies = 2\n')
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "s"), "--no-figures"]) == 0
    ent = read_recording(tmp_path / "s" / "recording.rrd")
    frames = 21  # t = 0, 0.01, ..., 0.2
    for arm in (0, 1):
        assert ent[f"world/simulate/arm_{arm}/arm/controlled"]["frames"] == frames
        for key in ("J_q", "J_u", "J_v"):
            assert ent[f"energy/simulate/arm_{arm}/{key}"]["frames"] == frames


def test_no_recording_flag(tmp_path):
    assert main(["reach", "--out", str(tmp_path), "--no-figures", "--no-recording"]) == 0
    assert not (tmp_path / "recording.rrd").exists()
