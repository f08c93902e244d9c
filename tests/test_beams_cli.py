"""``st3d-ld beams`` end to end: round trips, resume, manifest refusal, bad input, no torch."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from st3d_plugin.beams.labelling import label_beams
from st3d_plugin.beams.pointio import read_points, write_points
from st3d_plugin.cli.main import main
from test_beams_downsample import synthetic_scan

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def scans(tmp_path: Path) -> Path:
    """A KITTI root with three synthetic 64-beam sweeps."""
    folder = tmp_path / "kitti" / "training" / "velodyne"
    folder.mkdir(parents=True)
    for i in range(3):
        write_points(folder / f"{i:06d}.bin", synthetic_scan(per_beam=200, seed=i)[0])
    return tmp_path / "kitti"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["beams", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_label_round_trip(capsys, scans, tmp_path):
    scan = scans / "training" / "velodyne" / "000000.bin"
    out = tmp_path / "labels.npy"
    assert run(capsys, "label", scan, "--format", "kitti", "--beams", 64, "--output", out)[0] == 0
    labels = np.load(out)
    assert labels.dtype == np.int64 and labels.shape == (read_points(scan).shape[0],)
    np.testing.assert_array_equal(labels, label_beams(read_points(scan), 64))
    assert np.unique(labels).size == 64


def test_stats_json_on_folder_and_file(capsys, scans):
    code, out, _ = run(capsys, "stats", scans, "--format", "kitti", "--json")
    stats = json.loads(out)
    assert code == 0 and stats["frames"] == 3 and stats["beams"] == 64
    assert stats["points_per_beam"] == 200
    assert stats["vfov_deg"] == pytest.approx([-24.0, 3.0], abs=0.02)
    code, out, _ = run(capsys, "stats", scans / "training" / "velodyne" / "000001.bin",
                       "--json", "--beams", 64, "--method", "kmeans")
    assert code == 0 and json.loads(out)["frames"] == 1


def test_stats_real_nuscenes_ring(capsys, nuscenes_sweeps):
    code, out, _ = run(capsys, "stats", nuscenes_sweeps[0], "--format", "nuscenes", "--method",
                       "ring", "--json")
    stats = json.loads(out)
    assert code == 0 and stats["beams"] == 32 and stats["min_range_m"] == 3.0
    assert stats["vfov_deg"][0] == pytest.approx(-30.0, abs=1.0)
    assert stats["vfov_deg"][1] == pytest.approx(10.0, abs=1.0)


def test_downsample_keeps_layout_resumes_and_refuses_other_parameters(capsys, scans, tmp_path):
    dst = tmp_path / "out"
    code, out, _ = run(capsys, "downsample", scans, "--format", "kitti", "--beams", 64, "--mode",
                       "16*", "--output", dst, "--workers", 1, "--quiet")
    assert code == 0 and "3 frames written, 0 already done" in out
    written = sorted((dst / "training" / "velodyne").glob("*.bin"))
    assert [p.name for p in written] == ["000000.bin", "000001.bin", "000002.bin"]
    for src in sorted((scans / "training" / "velodyne").glob("*.bin")):
        original, pseudo = read_points(src), read_points(dst / "training" / "velodyne" / src.name)
        assert pseudo.shape[1] == 4
        assert pseudo.shape[0] == pytest.approx(original.shape[0] / 8, rel=0.02)
        assert {r.tobytes() for r in pseudo} <= {r.tobytes() for r in original}
    manifest = json.loads((dst / "beams_manifest.json").read_text())
    assert manifest["mode"] == "16*" and manifest["point_stride"] == 2
    mtimes = {p.name: p.stat().st_mtime_ns for p in written}
    written[1].unlink()
    code, out, _ = run(capsys, "downsample", scans, "--beams", 64, "--mode", "16*", "--output",
                       dst, "--quiet")
    assert code == 0 and "1 frames written, 2 already done" in out
    assert written[0].stat().st_mtime_ns == mtimes["000000.bin"]
    assert written[1].is_file()
    code, _, err = run(capsys, "downsample", scans, "--beams", 64, "--mode", "32", "--output", dst,
                       "--quiet")
    assert code == 2 and "other parameters ['beam_stride', 'mode', 'point_stride']" in err
    code, out, _ = run(capsys, "downsample", scans, "--beams", 64, "--mode", "32", "--output", dst,
                       "--quiet", "--overwrite")
    assert code == 0 and "3 frames written" in out
    assert read_points(written[0]).shape[0] == pytest.approx(64 * 200 / 2, rel=0.02)
    assert not list(dst.rglob("*.part"))


def test_downsample_with_workers_and_target_profile(capsys, scans, tmp_path):
    dst = tmp_path / "pool"
    code, out, _ = run(capsys, "downsample", scans, "--source-profile", "waymo_top",
                       "--target-profile", "nuscenes_hdl32e", "--output", dst, "--workers", 2,
                       "--quiet")
    assert code == 0 and "16* from 64 beams" in out
    assert json.loads((dst / "beams_manifest.json").read_text())["mode"] == "16*"
    single = tmp_path / "single"
    run(capsys, "downsample", scans, "--mode", "16*", "--output", single, "--workers", 1,
        "--quiet")
    for p in (dst / "training" / "velodyne").glob("*.bin"):  # the same frames, same seed
        assert p.read_bytes() == (single / "training" / "velodyne" / p.name).read_bytes()


def test_preview_and_plan_and_profiles(capsys, scans, tmp_path):
    png = tmp_path / "preview.png"
    code, _, _ = run(capsys, "preview", scans / "training" / "velodyne" / "000000.bin",
                     "--output", png, "--beams", 64, "--mode", "16*")
    assert code == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, _ = run(capsys, "plan", "--source", "waymo_top", "--target", "nuscenes_hdl32e")
    assert code == 0 and "= 16" in out and "64 -> 32 -> 16*" in out
    code, out, _ = run(capsys, "plan", "--source", "waymo_top", "--target", "nuscenes_hdl32e",
                       "--json")
    assert [s["name"] for s in json.loads(out)["stages"]] == ["32", "16*"]
    code, out, _ = run(capsys, "profiles")
    assert code == 0 and "kitti_hdl64e" in out and "waymo_top" in out


def _bad_scans(folder: Path) -> dict:
    folder.mkdir()
    good = synthetic_scan(beams=16, per_beam=100)[0]
    nan = good.copy()
    nan[3, 1] = np.nan
    files = {"truncated.bin": (b"\0" * 10, "not a multiple of the 16-byte"),
             "nan.bin": (nan.tobytes(), "NaN or infinite coordinates"),
             "empty.bin": (b"", "empty scan"),
             "few.bin": (good[:10].tobytes(), "10 points are fewer than num_beams=64"),
             "sixteen.bin": (good.tobytes(), "cannot support")}
    for name, (data, _) in files.items():
        (folder / name).write_bytes(data)
    return {folder / name: message for name, (_, message) in files.items()}


def test_bad_inputs_exit_2_naming_the_file(capsys, tmp_path):
    for path, message in _bad_scans(tmp_path / "bad").items():
        out = tmp_path / f"{path.stem}.npy"
        code, _, err = run(capsys, "label", path, "--beams", 64, "--method", "uniform",
                           "--output", out)
        assert code == 2, path
        assert str(path) in err and message in err, err
        assert not out.exists()
        single = tmp_path / f"dst_{path.stem}"
        code, _, err = run(capsys, "downsample", path, "--beams", 64, "--mode", "16",
                           "--method", "uniform", "--output", single, "--quiet")
        assert code == 3 and "1 of 1 frames failed" in err and message in err
        assert not (single / path.name).exists()
        code, _, err = run(capsys, "downsample", path, "--beams", 64, "--mode", "16",
                           "--method", "uniform", "--output", single, "--quiet", "--fail-fast")
        assert code == 2 and message in err and "failed" not in err
        assert not (single / path.name).exists()
        assert not list(tmp_path.rglob("*.part"))


@pytest.mark.parametrize("argv, message", [
    (["downsample", "{scan}", "--mode", "15", "--output", "{tmp}/o"], "should divide"),
    (["downsample", "{scan}", "--mode", "x", "--output", "{tmp}/o"], "unknown downsampling mode"),
    (["downsample", "{scan}", "--source-profile", "nope", "--target-profile", "vlp16",
      "--output", "{tmp}/o"], "unknown sensor profile 'nope'"),
    (["plan", "--source", "vlp16", "--target", "kitti_hdl64e"],
     "target_beams=72 should be <= source_beams=16"),
    (["label", "{scan}", "--beams", "64", "--method", "magic", "--output", "{tmp}/l.npy"],
     "unknown beam labelling method 'magic'"),
    (["stats", "{tmp}/missing"], "no such file or folder")])
def test_bad_arguments_exit_2(capsys, scans, tmp_path, argv, message):
    scan = scans / "training" / "velodyne" / "000000.bin"
    argv = [a.format(scan=scan, tmp=tmp_path) for a in argv]
    code, _, err = run(capsys, *argv)
    assert code == 2 and message in err, err
    assert not (tmp_path / "o" / "000000.bin").exists() and not (tmp_path / "l.npy").exists()


def _last_line_printed(code: str) -> str:
    """The last line ``code`` prints in a fresh interpreter (the checkout first on the path):
    what a fresh ``st3d-ld`` process imports, unaffected by this test process's imports."""
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, check=True)
    return result.stdout.strip().splitlines()[-1]


def test_beam_commands_do_not_import_torch(scans, tmp_path):
    scan = scans / "training" / "velodyne" / "000000.bin"
    code = (
        "import sys\n"
        "from st3d_plugin.cli.main import main\n"
        f"main(['beams', 'label', {str(scan)!r}, '--beams', '64', '--output', "
        f"{str(tmp_path / 'l.npy')!r}])\n"
        f"main(['beams', 'downsample', {str(scans)!r}, '--mode', '16*', '--output', "
        f"{str(tmp_path / 'd')!r}, '--workers', '1', '--quiet'])\n"
        "main(['beams', 'plan', '--source', 'waymo_top', '--target', 'nuscenes_hdl32e'])\n"
        "print(sorted(m for m in ('torch', 'matplotlib', 'sklearn') if m in sys.modules))\n")
    assert _last_line_printed(code) == "[]"
    help_run = subprocess.run([sys.executable, "-X", "importtime", "-m", "st3d_plugin.cli.main",
                               "beams", "--help"], cwd=REPO, capture_output=True, text=True,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    assert help_run.returncode == 0 and "downsample" in help_run.stdout
    assert "torch" not in {line.split("|")[-1].strip().split(".")[0]
                           for line in help_run.stderr.splitlines() if "|" in line}


def test_quiet_downsample_imports_only_its_command_group(scans, tmp_path):
    """Start-up (issue 15, item 5): `st3d-ld beams ...` imports the beams group alone (not the
    simulator, the integrations or YAML), and --quiet does not import tqdm."""
    code = (
        "import sys\n"
        "from st3d_plugin.cli.main import main\n"
        f"main(['beams', 'downsample', {str(scans)!r}, '--mode', '16*', '--output', "
        f"{str(tmp_path / 'd')!r}, '--workers', '1', '--quiet'])\n"
        "print(sorted(m for m in ('tqdm', 'yaml', 'st3d_plugin.sim', 'st3d_plugin.integrations',"
        " 'st3d_plugin.cli.train') if m in sys.modules))\n")
    assert _last_line_printed(code) == "[]"


def test_downsample_of_a_kitti_root_links_the_rest_of_it(capsys, scans, tmp_path):
    (scans / "ImageSets").mkdir()
    (scans / "ImageSets" / "val.txt").write_text("000000\n")
    (scans / "training" / "calib").mkdir()
    (scans / "training" / "calib" / "000000.txt").write_text("P2: 1\n")
    dst = tmp_path / "kitti_16s"
    code, out, _ = run(capsys, "downsample", scans, "--mode", "16*", "--output", dst,
                       "--workers", 1, "--quiet")
    assert code == 0 and "linked ImageSets, training/calib" in out
    assert (dst / "ImageSets").is_symlink() and (dst / "training" / "calib").is_symlink()
    assert (dst / "ImageSets" / "val.txt").read_text() == "000000\n"
    assert not (dst / "training" / "velodyne").is_symlink()  # the thinned scans themselves
    assert not (dst / "training" / "label_2").exists()  # SRC has none: nothing to link
    code, out, _ = run(capsys, "downsample", scans, "--mode", "16*", "--output", dst, "--quiet")
    assert code == 0 and "linked" not in out  # links already there are left alone
    bare = tmp_path / "bare"
    run(capsys, "downsample", scans, "--mode", "16*", "--output", bare, "--quiet", "--no-links")
    assert not (bare / "ImageSets").exists()


@pytest.fixture()
def mixed(scans: Path) -> dict:
    """The three good sweeps of ``scans`` renamed 000000, 000002, 000004, between a truncated
    000001 and a 000003 with a NaN point: {name: the reason a listing should give}."""
    folder = scans / "training" / "velodyne"
    for old, new in (("000002", "000004"), ("000001", "000002")):
        (folder / f"{old}.bin").rename(folder / f"{new}.bin")
    (folder / "000001.bin").write_bytes(b"\0" * 1234)
    nan = read_points(folder / "000002.bin")
    nan[5, 2] = np.nan
    write_points(folder / "000003.bin", nan)
    return {"000001.bin": "size 1234 bytes is not a multiple of the 16-byte kitti row",
            "000003.bin": "1 points have NaN or infinite coordinates (first at row 5)"}


def _listed(err: str, mixed: dict, scans: Path) -> None:
    """stderr lists each bad file, by its path, with its reason, one per line."""
    for name, message in mixed.items():
        path = scans / "training" / "velodyne" / name
        assert any(line.strip().startswith(f"{path}: ") and message in line
                   for line in err.splitlines()), err


@pytest.mark.parametrize("workers", [1, 2])
def test_downsample_finishes_the_good_frames_lists_the_bad_and_resumes(capsys, scans, mixed,
                                                                         tmp_path, workers):
    dst = tmp_path / "out"
    velodyne = dst / "training" / "velodyne"
    argv = ("downsample", scans, "--mode", "16*", "--output", dst, "--quiet")
    code, out, err = run(capsys, *argv, "--workers", workers)
    assert code == 3, err
    assert "3 frames written, 0 already done, 2 failed" in out
    assert "2 of 5 frames failed" in err
    _listed(err, mixed, scans)
    assert sorted(p.name for p in velodyne.glob("*.bin")) == ["000000.bin", "000002.bin",
                                                              "000004.bin"]
    manifest = json.loads((dst / "beams_manifest.json").read_text())
    assert manifest["complete"] is False and manifest["frames"] == 3
    assert sorted(manifest["failed"]) == ["training/velodyne/000001.bin",
                                          "training/velodyne/000003.bin"]
    assert mixed["000001.bin"] in manifest["failed"]["training/velodyne/000001.bin"]
    assert not list(dst.rglob("*.part"))
    # a rerun retries the failed frames only: still bad, still listed, still incomplete
    code, out, err = run(capsys, *argv)
    assert code == 3 and "0 frames written, 3 already done, 2 failed" in out
    _listed(err, mixed, scans)
    # fixed: the rerun makes the two missing frames and marks the folder complete
    folder = scans / "training" / "velodyne"
    for name in mixed:
        write_points(folder / name, synthetic_scan(per_beam=200, seed=int(name[:6]))[0])
    code, out, err = run(capsys, *argv)
    assert code == 0 and "2 frames written, 3 already done" in out and "failed" not in out + err
    manifest = json.loads((dst / "beams_manifest.json").read_text())
    assert manifest["complete"] is True and manifest["frames"] == 5 and manifest["failed"] == {}
    assert len(list(velodyne.glob("*.bin"))) == 5


def test_downsample_fail_fast_stops_at_the_first_bad_frame(capsys, scans, mixed, tmp_path):
    dst = tmp_path / "out"
    code, _, err = run(capsys, "downsample", scans, "--mode", "16*", "--output", dst, "--quiet",
                       "--workers", 1, "--fail-fast")
    assert code == 2 and mixed["000001.bin"] in err and mixed["000003.bin"] not in err
    assert [p.name for p in (dst / "training" / "velodyne").glob("*.bin")] == ["000000.bin"]
    assert json.loads((dst / "beams_manifest.json").read_text())["complete"] is False


def test_downsample_stops_when_the_reference_scan_is_bad(capsys, scans, tmp_path):
    first = scans / "training" / "velodyne" / "000000.bin"
    first.write_bytes(first.read_bytes()[:-4])  # the beam model of every frame is fitted on it
    code, _, err = run(capsys, "downsample", scans, "--mode", "16*", "--output", tmp_path / "o",
                       "--quiet", "--workers", 1)
    assert code == 2 and f"{first}: size" in err and "the first scan" in err
    assert not list((tmp_path / "o").rglob("*.bin"))


def test_stats_of_the_good_scans_lists_the_bad(capsys, scans, mixed):
    code, out, err = run(capsys, "stats", scans, "--json")
    assert code == 3, err
    stats = json.loads(out)
    assert stats["frames"] == 3 and stats["beams"] == 64 and stats["points_per_beam"] == 200
    assert sorted(Path(p).name for p in stats["failed"]) == ["000001.bin", "000003.bin"]
    assert "2 of 5 scans failed" in err
    _listed(err, mixed, scans)
    code, out, err = run(capsys, "stats", scans)  # text output too
    assert code == 3 and "frames: 3" in out and "failed: 2" in out
    code, out, err = run(capsys, "stats", scans, "--fail-fast")
    assert code == 2 and out == "" and mixed["000001.bin"] in err
    assert mixed["000003.bin"] not in err
    code, out, err = run(capsys, "stats", scans / "training" / "velodyne" / "000003.bin",
                         "--method", "uniform")
    assert code == 3 and out == "" and mixed["000003.bin"] in err
