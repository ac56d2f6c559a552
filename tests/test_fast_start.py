"""A fast start: light imports, the C kernels equal to the numba ones, the CSV writer equal
to pandas. No timings here (those are in benchmarks/bench_startup.py)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REAL_FILES, ROOT, checkout_env, real_file

#: modules that cost 0.1–1.5 s each to import
HEAVY = ("numba", "llvmlite", "scipy", "pandas", "matplotlib", "skfem", "sklearn", "lmfit",
         "dask", "gmsh", "skimage", "tqdm", "h5py", "cv2")


def _imported_after(code: str, **env) -> list[str]:
    probe = (code + "\nimport json, sys\n"
             f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & {set(HEAVY)!r})))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         cwd=ROOT, env=checkout_env(**env), check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_package_cli_and_parser_import_nothing_heavy():
    code = ("import rtdc_analysis, rtdc_analysis.cli\n"
            "rtdc_analysis.cli.build_parser()")
    assert _imported_after(code) == []


def test_contour_and_io_import_nothing_heavy():
    code = ("import rtdc_analysis.contour, rtdc_analysis.io, rtdc_analysis.io.columns_csv, "
            "rtdc_analysis._kernels")
    assert _imported_after(code) == []


def test_measure_command_imports_neither_numba_nor_pandas_nor_scipy(tmp_path):
    from rtdc_analysis import _kernels

    if _kernels.backend() != "c":
        pytest.skip("no C compiler: the numba kernels are used")
    src = real_file("blood_rbc_leukocytes.rtdc")
    out = tmp_path / "m.csv"
    code = ("from rtdc_analysis.cli import main\n"
            f"assert main(['measure', {str(src)!r}, '-o', {str(out)!r}, '--quiet']) == 0")
    assert set(_imported_after(code)) <= {"h5py", "cv2"}
    assert out.read_text().count("\n") == 19


def _random_contours(rng, n):
    out = []
    for i in range(n):
        m = int(rng.integers(3, 200))
        t = np.sort(rng.uniform(0, 2 * np.pi, m)) if i % 3 else np.linspace(0, 2 * np.pi, m,
                                                                            endpoint=False)
        if i % 7 == 0:
            t = rng.uniform(0, 2 * np.pi, m)  # self-intersecting
        r = 5 + rng.normal(0, 2.0 if i % 5 == 0 else 0.3, m)
        c = np.column_stack([r * np.cos(t) * rng.uniform(0.5, 2), r * np.sin(t)])
        if i % 11 == 0:
            c += rng.uniform(-1e6, 1e6, 2)
        if i % 13 == 0:
            c = c[::-1]
        if i % 19 == 0:
            c = np.round(c)
        out.append(c)
    out += [np.zeros((0, 2)), np.array([[0.0, 0], [1, 1]]), np.array([[0.0, 0], [1, 1], [2, 2]]),
            np.array([[0.0, 0], [1, 0], [1, 1], [np.nan, 0]]),
            np.array([[0.0, 0], [2, 0], [0, 2], [2, 2]]),
            np.array([[0, 0], [4, 0], [4, 4], [2, 4], [2, 6], [2, 4], [0, 4]], float)]
    return out


def _same(a, b) -> bool:
    a, b = np.atleast_1d(np.asarray(a)), np.atleast_1d(np.asarray(b))
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _both_kernels(pc, check_simple, n_modes=10, n_res=128):
    from rtdc_analysis import _contour_kernels as N
    from rtdc_analysis import _kernels as K
    from rtdc_analysis.contour import _trig_tables

    _, gc, gs, qc, qs = _trig_tables(n_modes, n_res)
    for seed, hull in ((True, True), (False, True), (True, False)):
        c = K.measure_packed(pc.points, pc.offsets, seed, hull, check_simple, n_res, gc, gs, qc, qs)
        n = N.measure_packed(pc.points, pc.offsets, seed, hull, check_simple, n_res, gc, gs, qc,
                             qs, 8)
        assert _same(c[0], n[0]) and _same(c[1], n[1]), (seed, hull)
    return gc, gs


@pytest.fixture(scope="module")
def c_backend():
    pytest.importorskip("numba")
    from rtdc_analysis import _kernels

    if _kernels.backend() != "c":
        pytest.skip("no C compiler")
    return _kernels


def test_c_kernels_equal_numba_kernels_bit_for_bit_on_real_masks(c_backend, shared_data):
    import h5py
    import hdf5plugin  # noqa: F401

    from rtdc_analysis import _contour_kernels as N
    from rtdc_analysis import contour

    for name in REAL_FILES:
        with h5py.File(real_file(name), "r") as h5:
            masks = np.ascontiguousarray(h5["events/mask"][:].astype(np.uint8))
        assert _same(c_backend.mask_bboxes(masks), N.mask_bboxes(masks))
        pts, offs = contour.contours_from_masks(masks)
        assert _same(c_backend.areas_packed(pts, offs), N.areas_packed(pts, offs))
        pc = contour.pack((pts, offs))
        _both_kernels(pc, check_simple=False)
        _both_kernels(pc, check_simple=True, n_modes=25, n_res=256)


def test_c_kernels_equal_numba_kernels_bit_for_bit_on_odd_contours(c_backend):
    from rtdc_analysis import _contour_kernels as N
    from rtdc_analysis import contour

    cs = _random_contours(np.random.default_rng(3), 600)
    pc = contour.pack(cs)
    gc, gs = _both_kernels(pc, check_simple=True)
    _both_kernels(contour.pack([np.round(c).astype(np.int64) for c in cs[:-3]]), True, 3, 64)
    for c in cs[::37]:
        c = np.asarray(c, float)
        got = c_backend.fourier_single(c[:, 0], c[:, 1], 128, gc, gs)
        ref = N.fourier_single(c[:, 0], c[:, 1], 128, gc, gs)
        assert all(_same(np.float64(a), np.float64(b)) for a, b in zip(got, ref))


def test_thread_count_does_not_change_results(c_backend):
    from rtdc_analysis import contour

    cs = _random_contours(np.random.default_rng(4), 1500)
    before = c_backend.get_num_threads()
    try:
        c_backend.set_num_threads(1)
        one = contour.measure(cs)
        c_backend.set_num_threads(3)
        three = contour.measure(cs)
    finally:
        c_backend.set_num_threads(before)
    assert one.equals(three)


def test_kernel_library_is_built_once_per_source(tmp_path, monkeypatch, c_backend):
    monkeypatch.setenv("RTDC_ANALYSIS_CACHE_DIR", str(tmp_path))
    path = c_backend.build()
    assert path.parent == tmp_path and path.exists()
    stamp = path.stat().st_mtime_ns
    assert c_backend.build() == path and path.stat().st_mtime_ns == stamp
    assert not list(tmp_path.glob("*.tmp*"))


def test_numba_fallback_is_chosen_by_the_environment():
    pytest.importorskip("numba")
    code = ("from rtdc_analysis import _kernels, contour\n"
            "import numpy as np\n"
            "assert _kernels.backend() == 'numba'\n"
            "t = contour.measure([np.array([[0., 0], [4, 0], [4, 3], [0, 3]])])\n"
            "assert t['area_um_raw'][0] == 12.0")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True,
                   env=checkout_env(RTDC_ANALYSIS_KERNELS="numba"))


@pytest.mark.parametrize("c_rows", [True, False], ids=["C", "python"])
def test_columns_csv_equals_pandas_to_csv(c_rows, monkeypatch):
    pd = pytest.importorskip("pandas")
    from rtdc_analysis import _kernels
    from rtdc_analysis.io import columns_csv

    if c_rows and _kernels.csv_rows() is None:
        pytest.skip("no C row formatter")
    if not c_rows:
        monkeypatch.setattr(_kernels, "csv_rows", lambda: None)
    rng = np.random.default_rng(5)
    n = 400
    special = [0.0, -0.0, np.inf, -np.inf, np.nan, 1e16, 1e15, 9999999999999998.0, 1e-4, 1e-5,
               123456.0, 1.5, -2.5e-7, 5e-324, 1.7976931348623157e308, 0.1 + 0.2]
    vals = np.concatenate([special, rng.random(n // 2) * 10.0 ** rng.integers(-30, 30, n // 2),
                           rng.normal(size=n - n // 2 - len(special))])
    with np.errstate(over="ignore"):
        f32 = vals.astype(np.float32)
    cols = {"a": vals, "n_points": np.arange(n, dtype=np.int64) - 7,
            "frame": np.arange(n, dtype=np.uint64) * 2**40, "f32": f32,
            "error": np.array(["", "x,y", 'q"z', "fewer than 3 points"] * (n // 4), dtype=object),
            "i32": np.arange(n, dtype=np.int32), "flag": np.arange(n) % 3 == 0,
            "view": np.column_stack([vals, vals])[:, 1], "a,b": vals[::-1]}
    with np.errstate(over="ignore"):
        ref = pd.DataFrame(cols).to_csv(index=False)
        assert columns_csv.format_csv(cols) == ref
    assert columns_csv.format_csv({"a": np.zeros(0)}) == \
        pd.DataFrame({"a": np.zeros(0)}).to_csv(index=False)


def test_triangulation_equals_scipy_bit_for_bit(tmp_path, monkeypatch, c_backend):
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import Delaunay

    from rtdc_analysis.io.lut import resolve_lut
    from rtdc_analysis.triangulation import Triangulation

    monkeypatch.setenv("RTDC_ANALYSIS_CACHE_DIR", str(tmp_path))
    lut = resolve_lut("ours")
    pts = np.column_stack([lut.data[:, 0] / lut.data[:, 0].max(),
                           lut.data[:, 1] / lut.data[:, 1].max()])
    ref = Delaunay(pts)
    built = Triangulation.of(pts, "t")
    cached = Triangulation.of(pts, "t")  # from the .npz
    assert len(list(tmp_path.glob("tri-t-*.npz"))) == 1 and cached._scipy is None
    rng = np.random.default_rng(6)
    s = ref.simplices
    q = np.vstack([rng.uniform(-0.05, 1.05, (5000, 2)), pts, (pts[s[:, 0]] + pts[s[:, 1]]) / 2])
    values = lut.data[:, 2]
    want = LinearNDInterpolator(ref, values)(q)
    for tri in (built, cached):
        assert np.array_equal(tri.find_simplex(q), ref.find_simplex(q))
        assert _same(tri.linear(q[:, 0], q[:, 1], values), want)


def test_emodulus_command_needs_no_scipy_nor_pandas_once_the_table_is_cached(tmp_path, shared_data, c_backend):
    src = real_file("wide_channel_issue_212.rtdc")
    code = ("from rtdc_analysis.cli import main\n"
            f"assert main(['emodulus', {str(src)!r}, '--lut', 'ours', '-o', "
            f"{str(tmp_path / 'e.csv')!r}, '--overwrite', '--quiet']) == 0")
    cache = str(tmp_path / "cache")
    first = _imported_after(code, RTDC_ANALYSIS_CACHE_DIR=cache)
    second = _imported_after(code, RTDC_ANALYSIS_CACHE_DIR=cache)
    assert "scipy" in first
    assert set(second) <= {"h5py"}


def test_segment_helpers_equal_scipy_ndimage():
    from scipy import ndimage

    from rtdc_analysis.background import _median_filter_1d
    from rtdc_analysis.segment import _label_mean_sd

    rng = np.random.default_rng(7)
    for n in [*range(1, 30), 101]:
        x = rng.normal(size=n)
        x[: n // 3] = np.round(x[: n // 3])  # ties
        for size in (1, 2, 5, 10, 11):
            if (n, size) == (4, 10):
                continue  # scipy 1.17 returns uninitialised values there (reads past the array)
            # equal values (of tied ±0 either may be picked)
            assert np.array_equal(_median_filter_1d(x, size), ndimage.median_filter(x, size=size))
    lab = rng.integers(0, 25, (4, 30, 50)).astype(np.int32)
    img = rng.normal(100, 20, lab.shape)
    idx = np.arange(1, 25)
    mean, sd = _label_mean_sd(img, lab, idx)
    assert _same(mean, ndimage.mean(img, lab, idx))
    assert _same(sd, ndimage.standard_deviation(img, lab, idx))
