"""`jaxseq render`: a tiny real render where OpenGL works, one clear line where it does not."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from jaxseq.app import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "summary_test_a.json"  # a real `jaxseq run configs/test_a.toml`


@pytest.fixture
def run_dir(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    s = json.loads(DATA.read_text())
    s["instance_path"] = str(ROOT / "configs" / "instances" / "test_a.json")
    (run / "summary.json").write_text(json.dumps(s))
    return run


def test_missing_gl_backend_is_one_line_exit_2(run_dir, monkeypatch, capsys):
    monkeypatch.setenv("JAXSEQ_NO_GL", "1")
    assert cli.main(["render", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no OpenGL backend" in err[0], err
    assert sorted(p.name for p in run_dir.iterdir()) == ["summary.json"]  # nothing written


def test_osmesa_without_its_library_is_one_line(run_dir):
    """MUJOCO_GL=osmesa where libOSMesa is missing: the one line, no "Exception ignored"
    traceback of MuJoCo's half-made GLContext after it."""
    env = dict(os.environ, MUJOCO_GL="osmesa")
    env.pop("JAXSEQ_NO_GL", None)
    p = subprocess.run([sys.executable, "-m", "jaxseq.app.cli", "render", str(run_dir), "--no-animation",
                        "--width", "32", "--height", "24"], capture_output=True, text=True, env=env, timeout=300)
    if p.returncode == 0:
        pytest.skip("osmesa works here")
    err = [l for l in p.stderr.splitlines() if l.strip() and not l.startswith("render:")]
    assert p.returncode == 2 and len(err) == 1 and "OpenGL backend" in err[0], p.stderr
    assert "Exception ignored" not in p.stderr and "Traceback" not in p.stderr


def test_not_a_run_folder(tmp_path, capsys):
    assert cli.main(["render", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "summary.json: not found" in err[0]


def test_old_joint_convention_refused(run_dir, capsys):
    """issue 14: a summary written before the KUKA axis convention would pose the model wrongly."""
    s = json.loads((run_dir / "summary.json").read_text())
    del s["joint_convention"]
    (run_dir / "summary.json").write_text(json.dumps(s))
    assert cli.main(["render", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "joint_convention: expected 'kuka', got None" in err[0], err
    assert sorted(p.name for p in run_dir.iterdir()) == ["summary.json"]  # nothing written


@pytest.mark.slow  # a rendering subprocess
def test_render_tiny_images(run_dir):
    """In a subprocess without MUJOCO_GL: MuJoCo picks its GL backend when first imported,
    so this checks that the `jaxseq` package chooses EGL before that happens."""
    env = dict(os.environ)
    env.pop("MUJOCO_GL", None)
    env.pop("JAXSEQ_NO_GL", None)
    out = run_dir / "pics"
    p = subprocess.run([sys.executable, "-m", "jaxseq.app.cli", "render", str(run_dir), "--out", str(out),
                        "--width", "64", "--height", "48", "--frames", "2"], capture_output=True, text=True, env=env, timeout=300)
    if p.returncode == 2 and "OpenGL backend" in p.stderr:
        assert len(p.stderr.strip().splitlines()) == 1  # the clear line, never a traceback
        pytest.skip(f"no GL here: {p.stderr.strip()}")
    assert p.returncode == 0, p.stderr
    from PIL import Image

    sheet = Image.open(out / "contact_sheet.png")
    assert sheet.size[0] > 200 and len(np.unique(np.asarray(sheet.convert("L")))) > 10  # a picture, not a blank
    gif = Image.open(out / "tour.gif")
    n = len(json.loads(DATA.read_text())["entry_points"])
    frames = sum(1 for _ in _frames(gif))
    assert frames == n * 2 + 1  # every closed-tour move at --frames 2, then the end pose
    shutil.rmtree(out)


def _frames(gif):
    try:
        while True:
            yield gif.tell()
            gif.seek(gif.tell() + 1)
    except EOFError:
        return
