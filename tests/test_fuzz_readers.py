"""Fuzz test of the readers (issue 17): damaged copies of the real recordings.

Every mutant of the six recordings in ``../shared/data`` — truncated, with
bits flipped (anywhere, and in the first 8 KiB where HDF5 keeps its
structure), or with one dataset, group or attribute deleted — is opened with
each reader of the package (``read_rtdc`` with every feature, stack, contour,
log and table read; ``read_table``; ``open_stack`` with every frame read).
Each must give a result with the right event count or the project's error
(:class:`~rtdc_analysis.errors.InputError`, naming the file): never another
exception, a crash or a hang.

The mutants are read in one child process (a crash of the HDF5 library or a
hang must not take pytest down); it prints one JSON line per mutant and stops
itself when one mutant takes longer than ``HANG_S``.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from conftest import REAL_FILES, SHARED_DATA, checkout_env

#: mutants per recording and kind in the default suite (6 files × 3 kinds × 12 = 216)
PER_KIND = 12
HANG_S = 30

WORKER = textwrap.dedent(r"""
    import faulthandler, json, pathlib, random, shutil, sys, warnings
    import h5py, hdf5plugin  # noqa: F401
    import numpy as np

    from rtdc_analysis.errors import InputError
    from rtdc_analysis.io import read_rtdc, read_table
    from rtdc_analysis.io.stacks import open_stack

    data, work, per_kind, hang_s, seed = (pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]),
                                          int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]))
    names = sys.argv[6:]
    warnings.simplefilter("ignore")
    rng = random.Random(seed)

    def objects(path):
        found = []
        with h5py.File(path, "r") as h5:
            h5.visit(found.append)
            found += [("@", k) for k in h5.attrs]
        return found

    def exercise(path):
        # read_rtdc: everything it offers
        with read_rtdc(path) as f:
            n = len(f)
            for name in f.features:
                assert len(f[name]) == n, f"feature {name}: {len(f[name])} values for {n} events"
            for name in ("image", "mask", "image_bg"):
                if f.has_stack(name):
                    rows = sum(len(c) for _, c in f.iter_chunks(name, 7))
                    assert name == "image_bg" or rows == n, f"{name}: {rows} of {n}"
            if f.has_contours:
                _, offsets = f.contours()
                assert len(offsets) == n + 1
            f.logs, f.tables, f.meta, f.pixel_size_um
        table = read_table(path)
        assert len(table) == n or not len(f.features), f"read_table: {len(table)} rows of {n}"
        stack = open_stack(path)
        for chunk in stack.iter_chunks(16):
            pass
        if stack.has_background:
            stack.read_background(0, stack.n_frames)
        stack.close()
        return n

    for name in names:
        src = data / name
        raw = src.read_bytes()
        n_true = exercise(src)
        for kind in ("truncate", "bitflip", "delete"):
            for k in range(per_kind):
                dst = work / f"{kind}-{k}-{name}"
                what = ""
                if kind == "truncate":
                    cut = rng.randrange(0, len(raw))
                    dst.write_bytes(raw[:cut])
                    what = f"first {cut} of {len(raw)} bytes"
                elif kind == "bitflip":
                    buf = bytearray(raw)
                    flips = []
                    for _ in range(rng.randint(1, 8)):
                        pos = rng.randrange(0, min(len(buf), 8192) if rng.random() < 0.5
                                            else len(buf))
                        bit = rng.randrange(8)
                        buf[pos] ^= 1 << bit
                        flips.append((pos, bit))
                    dst.write_bytes(bytes(buf))
                    what = f"bits {flips}"
                else:
                    shutil.copyfile(src, dst)
                    victim = rng.choice(objects(src))
                    with h5py.File(dst, "a") as h5:
                        if isinstance(victim, tuple):
                            del h5.attrs[victim[1]]
                        else:
                            del h5[victim]
                    what = f"deleted {victim}"
                print(json.dumps({"start": str(dst), "mutant": what}), flush=True)
                faulthandler.dump_traceback_later(hang_s, exit=True)
                try:
                    n = exercise(dst)
                    row = {"outcome": "result", "n": n, "n_true": n_true}
                except InputError as exc:
                    row = {"outcome": "input-error", "message": str(exc)}
                except Exception as exc:  # the readers' failure: reported, not raised
                    row = {"outcome": "foreign", "type": type(exc).__name__,
                           "message": str(exc)[:300]}
                finally:
                    faulthandler.cancel_dump_traceback_later()
                row.update(file=name, kind=kind, mutant=what, path=str(dst))
                print(json.dumps(row), flush=True)
                dst.unlink(missing_ok=True)
""")


def _run(tmp_path, per_kind, seed):
    script = tmp_path / "fuzz_worker.py"
    script.write_text(WORKER)
    work = tmp_path / "mutants"
    work.mkdir()
    proc = subprocess.run([sys.executable, str(script), str(SHARED_DATA), str(work), str(per_kind),
                           str(HANG_S), str(seed), *REAL_FILES], env=checkout_env(),
                          capture_output=True, text=True, timeout=1800)
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    done = [r for r in rows if "outcome" in r]
    started = [(r["start"], r["mutant"]) for r in rows if "start" in r]
    assert proc.returncode == 0, (f"the readers crashed or hung on {started[-1:]} "
                                  f"(exit {proc.returncode}): {proc.stderr[-2000:]}")
    return done


def _check(rows, expected):
    assert len(rows) == expected
    foreign = [r for r in rows if r["outcome"] == "foreign"]
    assert not foreign, "foreign exceptions:\n" + "\n".join(
        f"{r['file']} {r['mutant']}: {r['type']}: {r['message']}" for r in foreign[:10])
    wrong = [r for r in rows if r["outcome"] == "result" and r["n"] != r["n_true"]]
    assert not wrong, f"wrong event counts: {wrong[:5]}"
    for r in rows:
        if r["outcome"] == "input-error":
            assert r["path"] in r["message"], r  # the error names the file
    kinds = {(r["kind"], r["outcome"]) for r in rows}
    # the mutants are not all harmless: each kind produced errors the readers caught
    assert {k for k, o in kinds if o == "input-error"} == {"truncate", "bitflip", "delete"}


def test_damaged_recordings_give_a_result_or_a_clear_error(tmp_path):
    rows = _run(tmp_path, PER_KIND, seed=17)
    _check(rows, 3 * PER_KIND * len(REAL_FILES))


@pytest.mark.slow
def test_many_more_damaged_recordings(tmp_path):
    rows = _run(tmp_path, 120, seed=2017)
    _check(rows, 3 * 120 * len(REAL_FILES))
