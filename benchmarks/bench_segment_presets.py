"""Segmentation presets against the masks that Shape-In, dcnum and dcevent stored.

For every real recording in ``../shared/data`` this segments the stored event
images with the preset of the tool that made the file and with the default,
and prints per file: the events the tool found in those frames (``nevents``
where the file stores it, the stored count where ``index_online`` shows the file
is complete, else only the stored excerpt is known), our events, and for every
stored mask the IoU with the best of our masks of the same frame.

Run from the repository root (a few seconds per file, one core):

    OMP_NUM_THREADS=1 python benchmarks/bench_segment_presets.py [--json FILE] [--split-touching]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import h5py
import hdf5plugin  # noqa: F401
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
FILES = [
    "2020-10_image_bg.rtdc",
    "mask_contour_reference.rtdc",
    "blood_rbc_leukocytes.rtdc",
    "wide_channel_issue_212.rtdc",
    "dcnum_thresh_example.rtdc",
    "cytoshot-test-data.rtdc",
]


def made_by(attrs) -> tuple[str, str]:
    """(tool, matching preset) from the file's metadata."""
    if "pipeline:dcnum segmenter" in attrs:
        return "dcnum", "dcnum"
    if "user:dcevent ppid segmenter" in attrs:
        return "dcevent (CytoShot)", "dcevent"
    return "Shape-In", "shapein"


def stored(path):
    with h5py.File(path) as h5:
        ev = h5["events"]
        out = {"masks": ev["mask"][:] > 0, "frame": ev["frame"][:].astype(np.int64),
               "area_um": ev["area_um"][:].astype(float), "has_bg": "image_bg" in ev,
               "nevents": ev["nevents"][:] if "nevents" in ev else None,
               "index_online": ev["index_online"][:] if "index_online" in ev else None}
        out["tool"], out["preset"] = made_by(h5.attrs)
    return out


def tool_count(st) -> tuple[int | None, str]:
    """Events the tool found in the stored frames, and how that is known."""
    if st["nevents"] is not None:
        first = np.unique(st["frame"], return_index=True)[1]
        return int(st["nevents"][first].sum()), "nevents"
    io = st["index_online"]
    if io is not None and np.array_equal(np.diff(np.sort(io)), np.ones(len(io) - 1)):
        return len(io), "complete (index_online)"
    return None, "excerpt"


def best_iou(result, st) -> np.ndarray:
    """For every stored mask: IoU with the best of our masks of the same camera frame."""
    ours_frame = result.events["frame"].to_numpy()
    iou = np.zeros(len(st["masks"]))
    for i, m in enumerate(st["masks"]):
        for j in np.flatnonzero(ours_frame == st["frame"][i]):
            o = result.masks[j]
            iou[i] = max(iou[i], (o & m).sum() / (o | m).sum())
    return iou


def run(name: str, preset, st) -> dict:
    from rtdc_analysis.segment import segment_stack

    t0 = time.perf_counter()
    res = segment_stack(DATA / name, background="stored" if st["has_bg"] else "auto",
                        params=preset, keep_masks=True)
    seconds = time.perf_counter() - t0
    iou = best_iou(res, st)
    tool_n, how = tool_count(st)
    per_frame = None
    if st["nevents"] is not None:
        frames, first = np.unique(st["frame"], return_index=True)
        ours_per = np.array([(res.events["frame"].to_numpy() == f).sum() for f in frames])
        per_frame = int((ours_per == st["nevents"][first]).sum()), len(frames)
    return {"events_stored": len(st["masks"]), "events_tool": tool_n, "count_source": how,
            "events_ours": len(res.events), "frames_count_equal": per_frame,
            "iou_ge_095": float((iou >= 0.95).mean()), "iou_median": float(np.median(iou)),
            "iou_min": float(iou.min()), "iou": iou.round(4).tolist(),
            "outlines_filled": res.report["outlines_filled"],
            "fragments_merged": res.report["fragments_merged"],
            "touching_split": res.report["touching_split"], "seconds": seconds,
            "areas_ours_um2": res.events["area_um"].round(1).tolist(),
            "frames_ours": res.events["frame"].tolist()}


def known_cases(rows) -> list[str]:
    """The two failures reported in issue 16, with the default preset."""
    lines = []
    for name, ev in (("wide_channel_issue_212.rtdc", 9), ("cytoshot-test-data.rtdc", 2)):
        st = stored(DATA / name)
        r = rows[(name, "default")]
        frame = st["frame"][ev]
        areas = [a for a, f in zip(r["areas_ours_um2"], r["frames_ours"]) if f == frame]
        lines.append(f"- {name} event {ev} (frame {frame}): stored {st['area_um'][ev]:.1f} µm², "
                     f"default {' + '.join(f'{a:.1f}' for a in areas)} µm², "
                     f"IoU {r['iou'][ev]:.3f}")
    return lines


def main(argv=None) -> int:
    from rtdc_analysis.segment import PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=pathlib.Path, help="also write the numbers here")
    ap.add_argument("--split-touching", action="store_true",
                    help="add rows with split_touching=True")
    args = ap.parse_args(argv)
    rows = {}
    print("| file | made by | preset | background | events stored | tool's events in these "
          "frames | ours | IoU ≥ 0.95 | median IoU | min IoU |")
    print("| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in FILES:
        st = stored(DATA / name)
        variants = [st["preset"], "default"] if st["preset"] != "default" else ["default"]
        for v in variants:
            params = PRESETS[v]
            labels = [(v, params)]
            if args.split_touching:
                labels.append((v + " + split", params.replace(split_touching=True)))
            for label, p in labels:
                r = run(name, p, st)
                rows[(name, label)] = r
                tool = (f"{r['events_tool']} ({r['count_source']})" if r["events_tool"] is not None
                        else "≥ stored (excerpt)")
                if r["frames_count_equal"] is not None:
                    tool += f"; equal in {r['frames_count_equal'][0]}/{r['frames_count_equal'][1]} frames"
                print(f"| {name} | {st['tool']} | {label} | "
                      f"{'stored' if st['has_bg'] else 'estimated'} | {r['events_stored']} | "
                      f"{tool} | {r['events_ours']} | {100 * r['iou_ge_095']:.1f} % | "
                      f"{r['iou_median']:.4f} | {r['iou_min']:.3f} |")
                sys.stdout.flush()
    print()
    print("\n".join(known_cases(rows)))
    if args.json:
        args.json.write_text(json.dumps({f"{k[0]} | {k[1]}": v for k, v in rows.items()},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
