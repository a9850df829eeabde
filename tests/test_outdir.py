"""Output folders (jaxseq/app/_outdir.py): all-or-nothing under a real SIGKILL, locked across
processes, owned by the run that writes them.

The writer processes load ``_outdir.py`` by its path (it imports only the standard library),
so each starts in milliseconds and a kill lands inside ``write_outputs`` most of the time.
"""

import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import pytest

from jaxseq.app import _outdir
from jaxseq.app._outdir import OutputError, claim_output, output_lock, recover, write_outputs

OUTDIR_PY = pathlib.Path(_outdir.__file__)
N_FILES = 4
FILE_BYTES = 1 << 20  # large enough that writing and fsyncing a generation takes a while
KILLS = 12

# generation g writes N_FILES files of g's digits, plus odd.txt on odd generations: a folder
# is consistent when every file holds one generation and odd.txt is there exactly when it is odd
WRITER = r"""
import importlib.util, pathlib, sys
spec = importlib.util.spec_from_file_location("outdir", sys.argv[1])
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
if sys.argv[4] == "fallback":
    m._exchange = lambda a, b: False  # the two-rename path of filesystems without RENAME_EXCHANGE
out, gen = pathlib.Path(sys.argv[2]), int(sys.argv[3])
while True:
    gen += 1
    body = (b"%d\n" % gen) * (%(size)d // 8)
    files = {f"f{i}.bin": body for i in range(%(n)d)}
    if gen %% 2:
        files["odd.txt"] = str(gen)
    m.write_outputs(out, files, keep=())
    print(gen, flush=True)
""".replace("%(size)d", str(FILE_BYTES)).replace("%(n)d", str(N_FILES)).replace("%%", "%")


def _generation(out: pathlib.Path) -> int:
    """The one generation ``out`` holds; fails on a mixed or incomplete folder."""
    names = sorted(p.name for p in out.iterdir())
    gens = {int((out / f"f{i}.bin").read_bytes().split(b"\n", 1)[0]) for i in range(N_FILES)}
    assert len(gens) == 1, f"mixed generations {gens} in {names}"
    g = gens.pop()
    want = sorted([f"f{i}.bin" for i in range(N_FILES)] + (["odd.txt"] if g % 2 else []))
    assert names == want, (g, names)
    assert all((out / f"f{i}.bin").stat().st_size == FILE_BYTES // 8 * len(b"%d\n" % g) for i in range(N_FILES))
    return g


def _leftovers(out: pathlib.Path) -> list:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")
                  and p.name != f".{out.name}.lock")


@pytest.mark.parametrize("mode", ["exchange", "fallback"])
def test_sigkill_during_writes_leaves_one_whole_generation(tmp_path, mode):
    """SIGKILL a process rewriting the folder at random moments: each time the folder (after
    the next writer's :func:`recover`) holds exactly one generation, never older than the last
    one reported written, and nothing is left beside it.  Leftovers must have been seen at
    least once, so kills did land inside the swap."""
    out = tmp_path / "run"
    rng = random.Random(0)
    gen, saw_leftovers = 0, 0
    for _ in range(KILLS):
        p = subprocess.Popen([sys.executable, "-c", WRITER, str(OUTDIR_PY), str(out), str(gen), mode],
                             stdout=subprocess.PIPE, text=True)
        reported = int(p.stdout.readline())  # one generation written: the swap loop is running
        time.sleep(rng.uniform(0.0, 0.15))
        p.send_signal(signal.SIGKILL)
        rest = p.stdout.read().split()
        p.wait()
        reported = max([reported] + [int(x) for x in rest])
        saw_leftovers += bool(_leftovers(out))
        if out.exists():  # before recovery, the folder is never a mix (exchange: always there)
            _generation(out)
        else:
            assert mode == "fallback"
        with output_lock(out):
            recover(out)
        assert _leftovers(out) == []
        g = _generation(out)
        assert g >= reported, (g, reported)
        gen = g
    assert saw_leftovers > 0


def test_recover_removes_legacy_temp_folders(tmp_path):
    """The ``.NAME.xxxxxxxx`` folders earlier versions left on a kill go at the next write."""
    out = tmp_path / "run"
    (tmp_path / ".run.ab_c12z9").mkdir()
    (tmp_path / ".run.ab_c12z9" / "summary.json").write_text("{}")
    (tmp_path / ".other.ab_c12z9").mkdir()  # another folder's: left alone
    write_outputs(out, {"summary.json": "{}"}, keep=())
    assert _leftovers(out) == [] and (tmp_path / ".other.ab_c12z9").is_dir()


def test_run_owns_its_folder_export_adds_to_it(tmp_path):
    out = tmp_path / "run"
    write_outputs(out, {"summary.json": "6", "history.csv": "h"}, keep=())
    assert write_outputs(out, {"T.src": "s", "T.dat": "d"}) == []  # export: keeps the run's files
    assert sorted(os.listdir(out)) == ["T.dat", "T.src", "history.csv", "summary.json"]
    removed = write_outputs(out, {"summary.json": "2", "history.csv": "h2"}, keep=())
    assert removed == ["T.dat", "T.src"]
    assert sorted(os.listdir(out)) == ["history.csv", "summary.json"] and (out / "summary.json").read_text() == "2"
    note = _outdir.removed_note(out, removed)
    assert "\n" not in note and str(out) in note and "T.src" in note and "2 file(s)" in note


HOLDER = r"""
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("outdir", sys.argv[1])
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
with m.output_lock(sys.argv[2]):
    print("locked", flush=True)
    time.sleep(60)
"""


@pytest.fixture
def held(tmp_path):
    """``tmp_path/run`` locked by another process; yields ``(folder, pid)``."""
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(OUTDIR_PY), str(out)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    yield out, p.pid
    p.kill()
    p.wait()


def test_second_process_is_refused_naming_folder_and_pid(held):
    out, pid = held
    with pytest.raises(OutputError) as e:
        with claim_output(out):
            pass
    msg = str(e.value)
    assert "\n" not in msg and str(out) in msg and f"pid {pid}" in msg
    with pytest.raises(OutputError, match=f"pid {pid}"):
        write_outputs(out, {"summary.json": "{}"})
    assert not out.exists()


def test_lock_is_reentrant_and_released(tmp_path):
    out = tmp_path / "run"
    with claim_output(out):
        write_outputs(out, {"summary.json": "{}"}, keep=())  # the holder itself may write
    p = subprocess.run([sys.executable, "-c", HOLDER.replace("time.sleep(60)", "pass"), str(OUTDIR_PY), str(out)],
                       capture_output=True, text=True, timeout=30)
    assert p.stdout.strip() == "locked"


@pytest.mark.parametrize("make, expect", [
    (lambda d: (d / "f").write_text("x") and d / "f", "exists and is a file"),
    (lambda d: (d / "f").write_text("x") and d / "f" / "sub" / "run", "is a file, not a folder"),
])
def test_impossible_paths_refused(tmp_path, make, expect):
    out = make(tmp_path)
    with pytest.raises(OutputError, match=expect) as e:
        with claim_output(out):
            pass
    assert str(out) in str(e.value)


def test_foreign_folder_refused_jaxseq_folder_taken(tmp_path):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"holds no jaxseq results \(notes.txt\)"):
        with claim_output(tmp_path / "home"):
            pass
    assert (tmp_path / "home" / "notes.txt").read_text() == "mine"
    (tmp_path / "home" / "summary.json").write_text("{}")
    with claim_output(tmp_path / "home"):
        pass
