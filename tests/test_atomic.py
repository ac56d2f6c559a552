"""Safe writes (:mod:`rtdc_analysis.io.atomic`): a kill never leaves a partial file.

A real process is killed in the middle of writing an ``.rtdc`` file (the
two-writer test is finding 2 in ``test_issue17_findings.py``). The writer is
held inside its write by an image stack whose conversion to an array waits;
it announces that it is writing by creating a file, so the tests need no
sleeps to guess timings.
"""
from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import io
from rtdc_analysis.errors import InputError
from rtdc_analysis.io import atomic

from conftest import slow_writer

def _leftovers(folder, name):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{name}."))


def _meta(shape=(8, 10)):
    return io.make_meta(pixel_size_um=0.34, frame_rate_hz=2000, channel_width_um=20,
                        flow_rate_ul_s=0.04, medium="CellCarrier", roi_shape=shape)


@pytest.mark.parametrize("existing", [False, True], ids=["new", "replacing"])
def test_a_writer_killed_mid_write_leaves_no_partial_file(tmp_path, existing):
    target = tmp_path / "killed.rtdc"
    if existing:
        io.write_rtdc(target, pd.DataFrame({"deform": [0.1, 0.2, 0.3]}), _meta())
    proc = slow_writer(tmp_path, target, wait_s=60.0, n=5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    if existing:  # the old file, intact
        with io.read_rtdc(target) as f:
            assert len(f) == 3
            np.testing.assert_array_equal(f["deform"], [0.1, 0.2, 0.3])
    else:  # nothing under the target name
        assert not target.exists()
    stale = _leftovers(tmp_path, target.name)
    assert any(".tmp" in name for name in stale)  # the dead writer's temporary file
    # the next writer is not blocked by the dead one, and cleans up after it
    io.write_rtdc(target, pd.DataFrame({"deform": [0.5] * 4}), _meta(), overwrite=True)
    with io.read_rtdc(target) as f:
        assert len(f) == 4
    assert _leftovers(tmp_path, target.name) == []


def test_stale_temporaries_of_dead_writers_are_removed_live_ones_kept(tmp_path):
    target = tmp_path / "t.csv"
    dead = tmp_path / f".t.csv.{2**22 + 17}-0123abcd.tmp"  # no process holds t.csv's lock
    dead.write_text("half a table")
    old_style = tmp_path / ".u.h5.123.tmp"  # the fixed temporary name of older versions
    old_style.write_text("x")
    unrelated = tmp_path / ".hidden.tmp"
    unrelated.write_text("keep")
    with atomic.claim(tmp_path / "v.csv"):
        live = tmp_path / f".v.csv.{os.getpid()}-89abcdef.tmp"
        live.write_text("being written")
        removed = atomic.remove_stale_temporaries(tmp_path)
        assert sorted(p.name for p in removed) == sorted([dead.name, old_style.name])
        assert live.exists() and unrelated.exists()
    atomic.write_csv(target, pd.DataFrame({"a": [1]}))
    assert pd.read_csv(target)["a"].tolist() == [1]


def test_claims_refuse_busy_existing_and_own_input(tmp_path):
    out = tmp_path / "o.csv"
    out.write_text("old\n")
    with pytest.raises(atomic.OutputExistsError, match="--overwrite"):
        atomic.write_csv(out, pd.DataFrame({"a": [1]}))
    with pytest.raises(InputError, match="is the input"):
        atomic.check_output(out, overwrite=True, inputs=[tmp_path / "." / "o.csv"])
    with pytest.raises(InputError, match="does not exist"):
        atomic.check_output(tmp_path / "no" / "o.csv")
    errors = []
    with atomic.claim(out, overwrite=True):
        # the same thread may write what it claimed; another thread may not
        atomic.write_text(out, "mine\n", overwrite=True)

        def other():
            try:
                atomic.write_text(out, "theirs\n", overwrite=True)
            except atomic.OutputBusyError as exc:
                errors.append(exc)

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert len(errors) == 1 and out.read_text() == "mine\n"
    assert _leftovers(tmp_path, out.name) == []


def test_a_failed_write_keeps_the_existing_file(tmp_path):
    out = tmp_path / "keep.csv"
    atomic.write_csv(out, pd.DataFrame({"a": [1, 2]}))
    with pytest.raises(ZeroDivisionError):
        with atomic.atomic_path(out, overwrite=True) as tmp:
            tmp.write_text("a\n9\n")
            1 / 0
    assert pd.read_csv(out)["a"].tolist() == [1, 2]
    assert _leftovers(tmp_path, out.name) == []
