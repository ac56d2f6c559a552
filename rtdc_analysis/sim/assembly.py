"""Vectorised assembly of the mixed P2ᵈ × P1 forms and the fluid's shape derivative.

scikit-fem evaluates a decorated form once per pair of local basis functions
(34² = 1156 calls per P2/P1 tetrahedron) and builds the isoparametric mapping
anew for every moved mesh; both dominated the simulator's cost. Here the same
weak forms ((3.1)–(3.4) in :mod:`.fluid`, (3.5)–(3.9) in :mod:`.solid`) are
evaluated for all pairs at once (batched matrix products over quadrature
points, chunked over elements), on *geometry data*: a dict of the physical
basis-function values, gradients and weights of every element.

Geometry data come from

* :func:`assembly_data` of a scikit-fem composite basis (any mesh type), or
* :func:`moved_geometry` of a :class:`MixedSpace` (the topology, built once per
  mesh) and the current node positions — the fast path for ALE meshes that move
  every Newton iteration: the quadratic isoparametric map is evaluated here from
  reference tables, no scikit-fem basis is built.

The kernels are :func:`navier_stokes` (Jacobian and residual of
:class:`~rtdc_analysis.sim.fluid.NavierStokesForms`), :func:`neo_hookean`
(of :class:`~rtdc_analysis.sim.solid.NeoHookeanKelvinVoigt`) and
:func:`shape_derivative`, the exact derivative ∂R/∂X of the fluid residual with
respect to the mesh node positions (what an ALE Newton method needs), written
out from the perturbation rules of a moving mesh: for a node displacement
field V, δ(∇f) = −G(f)G(V) for every finite-element field f carried by the
mesh (G the 3×3 gradient including the hoop entry f_r/r), and
δ(w dx) = tr G(V) w dx. :func:`shape_derivative_complex_step` evaluates the
same derivative by complex-step differentiation of the element residuals (the
reference the analytic one is tested against).
"""
from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp

from rtdc_analysis.sim import tensors as tn

__all__ = [
    "MixedSpace",
    "assembly_data",
    "moved_geometry",
    "interpolate",
    "jacobian_pattern",
    "navier_stokes",
    "neo_hookean",
    "shape_derivative",
    "shape_derivative_complex_step",
]

_SCALAR_P2 = {
    "MeshTri1": "ElementTriP2", "MeshTri2": "ElementTriP2",
    "MeshQuad1": "ElementQuad2", "MeshQuad2": "ElementQuad2",
    "MeshTet1": "ElementTetP2", "MeshTet2": "ElementTetP2",
    "MeshHex1": "ElementHex2", "MeshHex2": "ElementHex2",
}
_QUADRATIC = {"MeshTri2": "ElementTriP2", "MeshTet2": "ElementTetP2"}

#: about this many float64 values per temporary array in the vectorised assembly (~50 MB)
_CHUNK_VALUES = 6_000_000


def _weight(x, axisymmetric, gap=None):
    if axisymmetric:
        return 2.0 * np.pi * x[1]
    return 1.0 if gap is None else gap


def _chunk_step(d, ns, npr, Q):
    nlu = ns * d
    # elements per chunk: the largest temporaries are (E_c, nlu, nlu) and (nlu, d, E_c, Q)
    per_elem = max(nlu * (nlu + npr), nlu * d * Q)
    return max(1, int(_CHUNK_VALUES // per_elem))


def _cached_on(basis, name: str, build):
    """``build()``, computed once per basis and kept on it as attribute ``name``."""
    cached = getattr(basis, name, None)
    if cached is None:
        cached = build()
        try:
            setattr(basis, name, cached)
        except AttributeError:  # pragma: no cover - slotted basis classes
            pass
    return cached


def _split_indices(basis):
    """``basis.split_indices()`` (velocity, pressure DOF indices), computed once per basis."""
    return _cached_on(basis, "_rtdc_split_indices", lambda: tuple(basis.split_indices()))


def split_bases(basis):
    """(vector basis for DOF numbering only, second basis) of a composite basis, built once.

    ``basis.split_bases()`` would evaluate the vector P2 basis at every quadrature
    point again (1.6 GB for a 36 k-tetrahedron mesh); only its DOF numbering is
    needed, so it is built on a one-point rule. The pressure basis is small.
    """
    def build():
        first, second = basis.elem.elems
        return (type(basis)(basis.mesh, first, basis.mapping, intorder=1),
                type(basis)(basis.mesh, second, basis.mapping, quadrature=basis.quadrature))

    return _cached_on(basis, "_rtdc_split_bases", build)


# -------------------------------------------------------------------------------------
# geometry data
# -------------------------------------------------------------------------------------
def assembly_data(basis):
    """Geometry data of a scikit-fem composite (vector P2 × P1) basis, cached on it.

    A dict: ``d``, ``ns``/``npr`` (local scalar P2 / P1 functions), ``phi``
    (ns, E, Q) values, ``grad`` (ns, d, E, Q) physical gradients, ``psi``
    (npr, E, Q), ``udofs`` (ns·d, E) and ``pdofs`` (npr, E) composite DOF
    indices (local vector DOF a·d + k), ``dx`` (E, Q) weights, ``x`` (d, E, Q)
    quadrature points, ``N``, ``iu``, ``nodes`` (ns, E) mesh node of each
    local P2 function, ``n_nodes``, ``doflocs``; geometry dicts pass through.
    """
    if isinstance(basis, dict):
        return basis
    return _cached_on(basis, "_rtdc_assembly_data", lambda: _assembly_data(basis))


def _assembly_data(basis):
    import skfem

    ub, pb = split_bases(basis)
    iu, ip = _split_indices(basis)
    scalar = skfem.CellBasis(
        basis.mesh, getattr(skfem, _SCALAR_P2[type(basis.mesh).__name__])(), basis.mapping, quadrature=basis.quadrature
    )
    d = basis.mesh.dim()
    ns = scalar.Nbfun
    dx = np.asarray(basis.dx)
    return dict(
        d=d, ns=ns, npr=pb.Nbfun,
        phi=np.array([scalar.basis[a][0] for a in range(ns)]),
        grad=np.array([scalar.basis[a][0].grad for a in range(ns)]),
        psi=np.array([pb.basis[c][0] for c in range(pb.Nbfun)]),
        udofs=iu[ub.element_dofs], pdofs=ip[pb.element_dofs], dx=dx,
        x=np.asarray(basis.global_coordinates()), N=basis.N, iu=iu,
        step=_chunk_step(d, ns, pb.Nbfun, dx.shape[1]), pattern=None,
        nodes=np.asarray(scalar.element_dofs), n_nodes=scalar.N, doflocs=basis.mesh.doflocs,
        reference=_reference_tables(basis),
    )


def _reference_tables(basis):
    """Scalar P2 / second-field shape functions on the reference element at the quadrature points."""
    import skfem

    scalar = getattr(skfem, _SCALAR_P2[type(basis.mesh).__name__])()
    second = basis.elem.elems[1]
    Xr, W = basis.X, basis.W
    ns, npr = scalar.doflocs.shape[0], second.doflocs.shape[0]
    return dict(
        phi=np.array([scalar.lbasis(Xr, a)[0] for a in range(ns)]),  # (ns, Q)
        dphi=np.array([scalar.lbasis(Xr, a)[1] for a in range(ns)]),  # (ns, dim, Q)
        psi=np.array([second.lbasis(Xr, c)[0] for c in range(npr)]),  # (npr, Q)
        W=np.asarray(W),
    )


class MixedSpace:
    """The topology of a vector-P2 × P1 composite basis on a quadratic mesh (MeshTri2 / MeshTet2).

    Built once per mesh connectivity from a scikit-fem basis (its DOF
    numbering and reference tables); :func:`moved_geometry` then gives the
    geometry data for any node positions of that mesh. ``basis`` is the
    scikit-fem basis on the mesh it was built from (for surface integrals
    and interpolation at arbitrary points).
    """

    def __init__(self, basis):
        name = type(basis.mesh).__name__
        if name not in _QUADRATIC:
            raise ValueError(f"MixedSpace needs a quadratic mesh (MeshTri2 or MeshTet2), got {name}")
        self.basis = basis
        data = assembly_data(basis)
        self.d, self.ns, self.npr, self.N = data["d"], data["ns"], data["npr"], data["N"]
        self.udofs, self.pdofs, self.nodes = data["udofs"], data["pdofs"], data["nodes"]
        self.n_nodes, self.iu = data["n_nodes"], data["iu"]
        self.reference = data["reference"]
        self.step = data["step"]
        self.pattern = None

    @property
    def reference_geometry(self):
        return assembly_data(self.basis)


def moved_geometry(space: MixedSpace, doflocs: np.ndarray) -> dict:
    """Geometry data of ``space``'s mesh with node positions ``doflocs`` (d, n_nodes) [m].

    The quadratic isoparametric map of every element is evaluated from the
    reference tables: x(ξ) = Σ X_a φ_a(ξ), ∇φ_a = (∂x/∂ξ)⁻ᵀ ∇_ξ φ_a,
    dx = |det ∂x/∂ξ| W — the values scikit-fem computes, without its per-basis
    set-up. ``det`` (E, Q) keeps the sign (the element orientation).
    """
    ref = space.reference
    d = space.d
    Xe = doflocs[:, space.nodes]  # (d, ns, E)
    dphi = ref["dphi"]  # (ns, d, Q)
    # Jm[i, j] = Σ_a X_ia ∂φ_a/∂ξ_j, as (E, ns) @ (ns, Q) products (BLAS; einsum is 10× slower here)
    XT = [np.ascontiguousarray(Xe[i].T) for i in range(d)]
    Jm = np.empty((d, d, Xe.shape[2], dphi.shape[2]))
    for i in range(d):
        for j in range(d):
            Jm[i, j] = XT[i] @ dphi[:, j, :]
    inv, det = tn.inverse_and_det(Jm)
    grad = np.empty((dphi.shape[0], d) + det.shape)
    for a in range(dphi.shape[0]):
        for i in range(d):
            g = dphi[a, 0, :] * inv[0, i]
            for j in range(1, d):
                g = g + dphi[a, j, :] * inv[j, i]
            grad[a, i] = g
    x = np.stack([XT[i] @ ref["phi"] for i in range(d)])
    E = Xe.shape[2]
    data = dict(
        d=space.d, ns=space.ns, npr=space.npr,
        phi=np.broadcast_to(ref["phi"][:, None, :], (space.ns, E, ref["phi"].shape[1])),
        grad=grad,
        psi=np.broadcast_to(ref["psi"][:, None, :], (space.npr, E, ref["psi"].shape[1])),
        udofs=space.udofs, pdofs=space.pdofs, dx=np.abs(det) * ref["W"][None, :], det=det,
        x=x, N=space.N, iu=space.iu,
        step=space.step, pattern=space.pattern, space=space,
        nodes=space.nodes, n_nodes=space.n_nodes, doflocs=doflocs, reference=ref,
    )
    return data


def interpolate(basis, x):
    """Vector field (value, gradient) and second field at the quadrature points, as DiscreteFields."""
    from skfem.element import DiscreteField

    A = assembly_data(basis)
    d, nsc = A["d"], A["ns"]
    E, Q = A["dx"].shape
    coef = x[A["udofs"]].reshape(nsc, d, E).transpose(2, 1, 0)  # [e, k, a]
    # batched matrix products over the elements (BLAS) instead of einsum
    uval = np.matmul(coef, A["phi"].transpose(1, 0, 2)).transpose(1, 0, 2)  # [k, e, q]
    G = A["grad"].transpose(2, 0, 1, 3).reshape(E, nsc, d * Q)  # [e, a, (j, q)]
    ugrad = np.matmul(coef, G).reshape(E, d, d, Q).transpose(1, 2, 0, 3)  # [k, j, e, q]
    pc = x[A["pdofs"]].T[:, None, :]  # [e, 1, c]
    pval = np.matmul(pc, A["psi"].transpose(1, 0, 2))[:, 0, :]
    return DiscreteField(np.ascontiguousarray(uval), np.ascontiguousarray(ugrad)), DiscreteField(pval)


# -------------------------------------------------------------------------------------
# sparsity patterns
# -------------------------------------------------------------------------------------
def _chunk_rows_cols(A, sl):
    """Global (row, col) of the local Jacobian entries of the elements ``sl``, in assembly order."""
    nlu, npr = A["ns"] * A["d"], A["npr"]
    ud = A["udofs"][:, sl].T  # (E_c, nlu)
    pd = A["pdofs"][:, sl].T  # (E_c, npr)
    rows = np.concatenate([np.repeat(ud, nlu, axis=1).ravel(), np.repeat(pd, nlu, axis=1).ravel(),
                           np.repeat(ud, npr, axis=1).ravel()])
    cols = np.concatenate([np.tile(ud, nlu).ravel(), np.tile(ud, npr).ravel(), np.tile(pd, nlu).ravel()])
    return rows, cols


#: patterns by connectivity: a moved mesh (ALE) with the same elements reuses its pattern
_PATTERN_CACHE: dict = {}
_PATTERN_CACHE_SIZE = 4


def _sorted_unique(a):
    """np.unique by sorting (numpy ≥ 2.3 picks a hash table for int64 here, 7× slower)."""
    a = np.sort(a)
    keep = np.empty(a.size, dtype=bool)
    keep[:1] = True
    np.not_equal(a[1:], a[:-1], out=keep[1:])
    return a[keep]


def jacobian_pattern(A):
    """CSR pattern of the mixed Jacobian and, per chunk, where each local entry goes.

    Built once per connectivity (the DOF maps), not per geometry: ALE steps
    and Newton iterations on a moved mesh reuse it.
    """
    if A.get("pattern") is not None:
        return A["pattern"]
    space = A.get("space")
    if space is not None and space.pattern is not None:
        A["pattern"] = space.pattern
        return space.pattern
    key = (A["N"], A["step"], A["udofs"].shape, hashlib.sha1(np.ascontiguousarray(A["udofs"])).hexdigest(),
           hashlib.sha1(np.ascontiguousarray(A["pdofs"])).hexdigest())
    pattern = _PATTERN_CACHE.get(key)
    if pattern is None:
        pattern = _build_pattern(A)
        if len(_PATTERN_CACHE) >= _PATTERN_CACHE_SIZE:
            _PATTERN_CACHE.pop(next(iter(_PATTERN_CACHE)))
        _PATTERN_CACHE[key] = pattern
    A["pattern"] = pattern
    if space is not None:
        space.pattern = pattern
    return pattern


def _build_pattern(A):
    E, step, N = A["dx"].shape[0], A["step"], A["N"]
    chunks = [slice(e0, min(E, e0 + step)) for e0 in range(0, E, step)]
    # two passes over the chunks instead of one global sort of all local entries
    # (34² per tetrahedron): memory stays at one chunk plus the pattern
    per_chunk = []
    for sl in chunks:
        r, c = _chunk_rows_cols(A, sl)
        u_c, inv_c = np.unique(r.astype(np.int64) * N + c, return_inverse=True)
        per_chunk.append((u_c, inv_c.astype(np.int32 if len(u_c) < 2**31 - 1 else np.int64)))
    unique = _sorted_unique(np.concatenate([u_c for u_c, _ in per_chunk]))
    itype = np.int32 if len(unique) < 2**31 - 1 else np.int64
    inverse = [np.searchsorted(unique, u_c).astype(itype)[inv_c] for u_c, inv_c in per_chunk]
    del per_chunk
    rows = unique // N
    indptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=N), out=indptr[1:])
    return dict(indices=(unique % N).astype(itype), indptr=indptr.astype(itype), nnz=len(unique), inverse=inverse)


def _pairs(left, right, weight, Ec, Q):
    """Σ_q left[i, e, q] weight[e, q] right[j, e, q] -> (e, i, j)."""
    lt = left.reshape(left.shape[0], Ec, Q).transpose(1, 0, 2)  # (e, i, q)
    rt = (right.reshape(right.shape[0], Ec, Q) * weight).transpose(1, 2, 0)  # (e, q, j)
    return np.matmul(lt, rt)


# -------------------------------------------------------------------------------------
# power-law Navier–Stokes (3.1)–(3.4)
# -------------------------------------------------------------------------------------
def _fluid_chunk(ns_forms, A, w, sl):
    """Per-chunk arrays shared by the residual, the Jacobian and the shape derivative."""
    d, nsc = A["d"], A["ns"]
    axi = ns_forms.axisymmetric
    c = {}
    c["phi"], c["G"], c["psi"] = A["phi"][:, sl], A["grad"][:, :, sl], A["psi"][:, sl]
    X = A["x"][:, sl]
    c["dxw"] = A["dx"][sl] * _weight(X, axi, ns_forms.gap_height_m)
    c["eta"] = np.asarray(w["eta"])[sl]
    S_u = np.asarray(w["strain"])[:, :, sl]
    c["S"] = S_u
    c["uv"], c["ug"] = np.asarray(w["u"])[:, sl], np.asarray(w["u"].grad)[:, :, sl]
    c["p"] = np.asarray(w["p"])[sl]
    c["inv_r"] = 1.0 / X[1] if axi else None
    G, phi = c["G"], c["phi"]
    # T[a, k] = S_u : S(φ_a e_k); Dv[a, k] = div(φ_a e_k)
    T = np.empty((nsc, d) + c["dxw"].shape)
    for k in range(d):
        T[:, k] = S_u[k, 0] * G[:, 0]
        for j in range(1, d):
            T[:, k] += S_u[k, j] * G[:, j]
    Dv = G.copy()
    if axi:
        c["hoop"] = np.asarray(w["hoop"])[sl]
        T[:, 1] += c["hoop"] * phi * c["inv_r"]
        Dv[:, 1] += phi * c["inv_r"]
    c["T"], c["Dv"] = T, Dv
    c["div_u"] = np.einsum("iieq->eq", c["ug"]) + (c["uv"][1] * c["inv_r"] if axi else 0.0)
    rho = ns_forms.fluid.density_kg_m3
    acc = np.zeros_like(c["uv"])
    if ns_forms.inertia:
        acc = acc + np.einsum("kjeq,jeq->keq", c["ug"], np.asarray(w["conv"])[:, sl])
    if w["inv_dt"]:
        acc = acc + w["inv_dt"] * (c["uv"] - np.asarray(w["u_prev"])[:, sl])
    force = rho * acc - np.asarray(w["force"])[:, sl]
    if ns_forms.depth_averaged:
        force = force + np.asarray(w["fric"])[sl] * c["uv"]
    c["force"] = force
    return c


def navier_stokes(ns_forms, A, w, jacobian=True):
    """Jacobian (CSR, or None) and residual of :class:`~rtdc_analysis.sim.fluid.NavierStokesForms`."""
    d, nsc = A["d"], A["ns"]
    E, Q = A["dx"].shape
    axi = ns_forms.axisymmetric
    rho = ns_forms.fluid.density_kg_m3
    N = A["N"]
    R = np.zeros(N)
    if jacobian:
        pattern = jacobian_pattern(A)
        data = np.zeros(pattern["nnz"])
    for chunk, e0 in enumerate(range(0, E, A["step"])):
        sl = slice(e0, min(E, e0 + A["step"]))
        c = _fluid_chunk(ns_forms, A, w, sl)
        phi, G, psi, dxw, eta, T, Dv = c["phi"], c["G"], c["psi"], c["dxw"], c["eta"], c["T"], c["Dv"]
        ru = np.einsum("akeq,eq->eak", T, 2.0 * eta * dxw) - np.einsum("akeq,eq->eak", Dv, c["p"] * dxw)
        ru = ru + np.einsum("aeq,keq,eq->eak", phi, c["force"], dxw)
        rp = -np.einsum("ceq,eq->ec", psi, c["div_u"] * dxw)
        R += np.bincount(A["udofs"][:, sl].T.ravel(), weights=ru.reshape(-1), minlength=N)
        R += np.bincount(A["pdofs"][:, sl].T.ravel(), weights=rp.reshape(-1), minlength=N)
        if not jacobian:
            continue
        Ec = phi.shape[1]
        ew = eta * dxw
        Gflat = G.reshape(nsc * d, Ec, Q)  # index a*d + l
        M = _pairs(Gflat, Gflat, ew, Ec, Q).reshape(Ec, nsc, d, nsc, d)  # [e, a, l, b, k]
        Kuu = np.ascontiguousarray(M.transpose(0, 1, 4, 3, 2))  # ∂_l φ_a ∂_k φ_b -> [e, a, k, b, l]
        diag = np.einsum("eaibi->eab", M)  # ∇φ_a·∇φ_b
        if axi:
            Kuu[:, :, 1, :, 1] += _pairs(phi, phi, 2.0 * ew * c["inv_r"] ** 2, Ec, Q)
        if not ns_forms.fluid.is_newtonian:
            Tflat = T.reshape(nsc * d, Ec, Q)
            T_trial = Tflat
            if ns_forms.depth_averaged:
                # g also depends on |ū|² through the gap shear rate
                c2half = 0.5 * ns_forms.gap_shear_per_speed**2
                T_trial = (T + c2half * c["uv"][None, :, :, :] * phi[:, None]).reshape(nsc * d, Ec, Q)
            Kuu += _pairs(Tflat, T_trial, 8.0 * np.asarray(w["deta"])[sl] * dxw, Ec, Q).reshape(Ec, nsc, d, nsc, d)
        if ns_forms.depth_averaged:
            diag = diag + _pairs(phi, phi, np.asarray(w["fric"])[sl] * dxw, Ec, Q)
            dfr = 2.0 * np.asarray(w["dfric"])[sl] * dxw
            for k in range(d):
                for m in range(d):
                    Kuu[:, :, k, :, m] += _pairs(phi, phi, dfr * c["uv"][k] * c["uv"][m], Ec, Q)
        if ns_forms.inertia:
            conv = np.asarray(w["conv"])[:, sl]
            c_grad = np.einsum("jeq,bjeq->beq", conv, G)  # c·∇φ_b
            diag = diag + _pairs(phi, c_grad, rho * dxw, Ec, Q)
            if w["newton_conv"]:
                for k in range(d):
                    for m in range(d):
                        Kuu[:, :, k, :, m] += _pairs(phi, phi, rho * dxw * c["ug"][k, m], Ec, Q)
        if w["inv_dt"]:
            diag = diag + _pairs(phi, phi, rho * w["inv_dt"] * dxw, Ec, Q)
        for k in range(d):
            Kuu[:, :, k, :, k] += diag
        Bpu = -_pairs(psi, Dv.reshape(nsc * d, Ec, Q), dxw, Ec, Q)  # (e, c, a*d + k)
        vals = np.concatenate([Kuu.reshape(-1), Bpu.reshape(-1), np.transpose(Bpu, (0, 2, 1)).reshape(-1)])
        data += np.bincount(pattern["inverse"][chunk], weights=vals, minlength=data.size)
    J = None
    if jacobian:
        J = sp.csr_matrix((data, pattern["indices"], pattern["indptr"]), shape=(N, N))
        J.has_sorted_indices = True
    return J, R


def shape_derivative(ns_forms, A, w, *, frame_rate_s=0.0, elements=None):
    """∂R/∂X of the fluid residual with respect to the mesh node positions (CSR, N × d·n_nodes).

    Column ``m·n_nodes + n`` belongs to coordinate m of P2 node n;
    ``elements`` (indices) restricts it to the contributions of those elements
    (the columns of their nodes are then exact for nodes that only they touch,
    e.g. the elements around a boundary for that boundary's nodes). Exact for
    the forms of :meth:`~rtdc_analysis.sim.fluid.NavierStokesForms.coefficients`
    (steady, transient with a frozen u_prev, frame velocity); ``frame_rate_s``
    is ∂w_frame/∂X when the frame velocity is the mesh velocity of the
    current node positions (the BDF coefficient a₀; 0 for a fixed frame).
    Not for the depth-averaged model.

    With V = φ_b e_m, G(V) its 3×3 gradient and G(u) that of u (hoop entries
    included), the residual's integrand I_ak (test function φ_a e_k) changes by
    I_ak tr G(V) (the weight) plus the change of every gradient,
    δG(f) = −G(f)G(V).
    """
    if ns_forms.depth_averaged:
        raise NotImplementedError("the shape derivative is implemented for cartesian and axisymmetric geometry")
    d, nsc, npr = A["d"], A["ns"], A["npr"]
    E, Q = A["dx"].shape
    axi = ns_forms.axisymmetric
    rho = ns_forms.fluid.density_kg_m3
    nodes, n_nodes = A["nodes"], A["n_nodes"]
    nlu = nsc * d
    vals, rows, cols = [], [], []
    chunks = ([slice(e0, min(E, e0 + A["step"])) for e0 in range(0, E, A["step"])] if elements is None else
              [elements[i:i + A["step"]] for i in range(0, len(elements), A["step"])])
    for sl in chunks:
        c = _fluid_chunk(ns_forms, A, w, sl)
        phi, G, psi, dxw, eta, T, Dv, S, ug = (c[k] for k in ("phi", "G", "psi", "dxw", "eta", "T", "Dv", "S", "ug"))
        Ec = phi.shape[1]
        # residual integrand I[a, k] of each test function (without the weight)
        Iak = 2.0 * eta * T - c["p"] * Dv + phi[:, None] * c["force"][None]
        SG = np.einsum("kjeq,bjeq->bkeq", S, G)  # (S ∇φ_b)_k
        UG = np.einsum("imeq,aieq->ameq", ug, G)  # (G(u)ᵀ ∇φ_a)_m
        dg = -4.0 * np.einsum("imeq,bieq->bmeq", ug, SG)  # δg of V = φ_b e_m
        if axi:
            dg[:, 1] -= 4.0 * c["hoop"] ** 2 * phi * c["inv_r"]
        flat = lambda a: a.reshape(nlu, Ec, Q)  # noqa: E731 - (a, k) -> a·d + k
        # [e, (a, k), (b, m)]: the weight's change and the viscosity's change
        K = _pairs(flat(Iak), flat(Dv), dxw, Ec, Q)
        if not ns_forms.fluid.is_newtonian:
            K += _pairs(flat(T), flat(dg), 2.0 * np.asarray(w["deta"])[sl] * dxw, Ec, Q)
        # [e, (a, m), (b, k)]: −2η S(u):(G(v)G(V)) − η ∂_kφ_b (G(u)ᵀ∇φ_a)_m + p tr(G(v)G(V))
        L = _pairs(flat(G), flat(-2.0 * eta * SG + c["p"] * G), dxw, Ec, Q)
        L += _pairs(flat(UG), flat(G), -eta * dxw, Ec, Q)
        K += L.reshape(Ec, nsc, d, nsc, d).transpose(0, 1, 4, 3, 2).reshape(Ec, nlu, nlu)
        K = K.reshape(Ec, nsc, d, nsc, d)
        # −η G(u)_km ∇φ_a·∇φ_b
        Gflat = G.reshape(nlu, Ec, Q)
        for k in range(d):
            for m in range(d):
                M = _pairs(Gflat, Gflat, -eta * ug[k, m] * dxw, Ec, Q).reshape(Ec, nsc, d, nsc, d)
                K[:, :, k, :, m] += np.einsum("eaibi->eab", M)
        if axi:
            K[:, :, 1, :, 1] += _pairs(phi, phi, (c["p"] - 4.0 * eta * c["hoop"]) * c["inv_r"] ** 2 * dxw, Ec, Q)
        if ns_forms.inertia:
            conv = np.asarray(w["conv"])[:, sl]
            c_grad = np.einsum("jeq,bjeq->beq", conv, G)
            for k in range(d):
                for m in range(d):
                    K[:, :, k, :, m] -= _pairs(phi, c_grad, rho * ug[k, m] * dxw, Ec, Q)
                    if frame_rate_s:
                        K[:, :, k, :, m] -= _pairs(phi, phi, rho * frame_rate_s * ug[k, m] * dxw, Ec, Q)
        # pressure rows: ∫ ψ_c (tr(G(u)G(V)) − div u tr G(V)) w dx
        Y = UG.copy()
        if axi:
            Y[:, 1] += c["hoop"] * phi * c["inv_r"]
        P = _pairs(psi, flat(Y - c["div_u"][None, None] * Dv), dxw, Ec, Q)
        local = np.concatenate([K.reshape(Ec, nlu, nlu), P], axis=1)  # (Ec, nlu + npr, nlu)
        gl_rows = np.vstack([A["udofs"][:, sl], A["pdofs"][:, sl]]).T  # (Ec, nloc)
        nd_c = nodes[:, sl]
        gl_cols = (np.arange(d)[None, None, :] * n_nodes + nd_c.T[:, :, None]).reshape(Ec, nlu)
        rows.append(np.repeat(gl_rows, nlu, axis=1).ravel())
        cols.append(np.tile(gl_cols, (1, nlu + npr)).ravel())
        vals.append(local.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(A["N"], d * n_nodes))


def _element_residuals(ns_forms, ref, Xe, Ue, Pe):
    """Local residuals (E, ns·d) and (E, npr) of the steady forms on elements with node positions ``Xe``.

    ``Xe`` (d, E, ns) node coordinates (complex for complex-step derivatives),
    ``Ue`` (d, E, ns) velocity coefficients, ``Pe`` (E, npr). The map, the
    gradients, the weight (2πr) and the hoop terms are recomputed from ``Xe``.
    """
    phi, dphi, psi, W = ref["phi"], ref["dphi"], ref["psi"], ref["W"]
    d = Xe.shape[0]
    Jm = np.einsum("iea,ajq->ijeq", Xe, dphi)
    inv, det = tn.inverse_and_det(Jm)
    sign = np.sign(det.real)
    G = np.einsum("ajq,jieq->aieq", dphi, inv)
    xq = np.einsum("iea,aq->ieq", Xe, phi)
    dxw = det * sign * W[None, :] * _weight(xq, ns_forms.axisymmetric, None)
    u = np.einsum("kea,aq->keq", Ue, phi)
    gu = np.einsum("kea,ajeq->kjeq", Ue, G)
    p = np.einsum("ec,cq->eq", Pe, psi)
    S = tn.sym(gu)
    g = 2.0 * tn.sym_inner(gu, gu)
    axi = ns_forms.axisymmetric
    if axi:
        inv_r = 1.0 / xq[1]
        hoop = u[1] * inv_r
        g = g + 2.0 * hoop**2
    fluid = ns_forms.fluid
    if fluid.is_newtonian:
        eta = fluid.consistency_pa_sn + 0.0 * g
    else:
        gb = np.where(g.real > fluid.shear_rate_sq_floor_s2, g, fluid.shear_rate_sq_floor_s2)
        eta = fluid.consistency_pa_sn * gb ** (0.5 * (fluid.flow_index - 1.0))
    ns_, E = phi.shape[0], Xe.shape[1]
    T = np.empty((ns_, d) + g.shape, dtype=G.dtype)
    for k in range(d):
        T[:, k] = S[k, 0] * G[:, 0]
        for j in range(1, d):
            T[:, k] += S[k, j] * G[:, j]
    Dv = G.copy()
    if axi:
        T[:, 1] += hoop * phi[:, None, :] * inv_r
        Dv[:, 1] += phi[:, None, :] * inv_r
    div_u = np.einsum("iieq->eq", gu) + (u[1] * inv_r if axi else 0.0)
    ru = np.einsum("akeq,eq->eak", T, 2.0 * eta * dxw) - np.einsum("akeq,eq->eak", Dv, p * dxw)
    if ns_forms.inertia:
        acc = np.einsum("kjeq,jeq->keq", gu, u)
        ru = ru + fluid.density_kg_m3 * np.einsum("aq,keq,eq->eak", phi, acc, dxw)
    rp = -np.einsum("cq,eq->ec", psi, div_u * dxw)
    return ru.reshape(E, ns_ * d), rp


def shape_derivative_complex_step(ns_forms, A, x, *, complex_step: float = 1e-20):
    """:func:`shape_derivative` of the steady forms (c = u, no time term) by complex-step differentiation.

    Each element's residual depends only on its own nodes, so perturbing the
    same local node of every element at once gives one column block of all
    element matrices per (local node, coordinate): ns·d complex evaluations of
    the element residual, exact to round-off. The reference for tests.
    """
    ref = A["reference"]
    d, nsc, npr, N = A["d"], A["ns"], A["npr"], A["N"]
    nodes, n_nodes = A["nodes"], A["n_nodes"]
    E = nodes.shape[1]
    doflocs = A["doflocs"]
    h = complex_step * float(np.max(np.ptp(doflocs, axis=1)))
    nloc = nsc * d + npr
    step = max(1, int(_CHUNK_VALUES // (4 * nsc * d * ref["W"].size)))
    rows_all, cols_all, vals_all = [], [], []
    for e0 in range(0, E, step):
        sl = slice(e0, min(E, e0 + step))
        nd_c = nodes[:, sl]
        Xe = np.ascontiguousarray(doflocs[:, nd_c].transpose(0, 2, 1)).astype(complex)  # (d, Ec, ns)
        Ec = Xe.shape[1]
        Ue = x[A["udofs"][:, sl]].reshape(nsc, d, Ec).transpose(1, 2, 0)
        Pe = x[A["pdofs"][:, sl]].T
        local = np.empty((Ec, nloc, nsc * d))
        for a0 in range(nsc):
            for m in range(d):
                Xe[m, :, a0] += 1j * h
                ru, rp = _element_residuals(ns_forms, ref, Xe, Ue, Pe)
                Xe[m, :, a0] -= 1j * h
                local[:, : nsc * d, a0 * d + m] = ru.imag / h
                local[:, nsc * d:, a0 * d + m] = rp.imag / h
        gl_rows = np.vstack([A["udofs"][:, sl], A["pdofs"][:, sl]]).T
        gl_cols = (np.arange(d)[None, None, :] * n_nodes + nd_c.T[:, :, None]).reshape(Ec, nsc * d)
        rows_all.append(np.repeat(gl_rows, nsc * d, axis=1).ravel())
        cols_all.append(np.tile(gl_cols, (1, nloc)).ravel())
        vals_all.append(local.ravel())
    return sp.coo_matrix((np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
                         shape=(N, d * n_nodes)).tocsr()


# -------------------------------------------------------------------------------------
# neo-Hookean Kelvin–Voigt solid (3.5)–(3.9)
# -------------------------------------------------------------------------------------
def _gradient_component_table(material, d):
    """For each non-zero gradient entry c = (i, j): the displacement component and the
    derivative that feed it ((i, j) for i, j < d), or the hoop entry (2, 2) = w_r/R."""
    table = []
    for c, (i, j) in enumerate(material.components()):
        if i < d and j < d:
            table.append((c, i, j))
        elif (i, j) == (2, 2) and material.geometry == "axisymmetric":
            table.append((c, 1, None))
    return table


def neo_hookean(material, A, w, jacobian=True):
    """Tangent (CSR, or None) and residual of :class:`~rtdc_analysis.sim.solid.NeoHookeanKelvinVoigt`."""
    d, nsc, npr, N = A["d"], A["ns"], A["npr"], A["N"]
    E, Q = A["dx"].shape
    nlu = nsc * d
    nc = len(material.components())
    table = _gradient_component_table(material, d)
    axi = material.geometry == "axisymmetric"
    P, Am, B = np.asarray(w["P"]), w["A"], w["B"]
    Jdet, p, inv_kappa = np.asarray(w["J"]), np.asarray(w["p"]), float(w["inv_kappa"])
    R = np.zeros(N)
    if jacobian:
        pattern = jacobian_pattern(A)
        data = np.zeros(pattern["nnz"])
    pp_blocks = []
    for chunk, e0 in enumerate(range(0, E, A["step"])):
        sl = slice(e0, min(E, e0 + A["step"]))
        phi, G, psi = A["phi"][:, sl], A["grad"][:, :, sl], A["psi"][:, sl]
        X = A["x"][:, sl]
        Ec = phi.shape[1]
        wq = A["dx"][sl] * (2.0 * np.pi * X[1] if axi else 1.0)  # (Ec, Q)
        # Dc[e, q, (a, k), c]: gradient entry c of the basis function φ_a e_k
        Dc = np.zeros((Ec, Q, nsc, d, nc))
        for c, i, j in table:
            Dc[:, :, :, i, c] = (G[:, j] if j is not None else phi / X[1]).transpose(1, 2, 0)
        Dc = Dc.reshape(Ec, Q, nlu, nc)
        Pt = P[:, sl].transpose(1, 2, 0)  # (Ec, Q, nc)
        ru = np.einsum("eqic,eqc,eq->ei", Dc, Pt, wq)
        cons = (Jdet[sl] - 1.0 - inv_kappa * p[sl]) * wq
        rp = np.einsum("ceq,eq->ec", psi, cons)
        R += np.bincount(A["udofs"][:, sl].T.ravel(), weights=ru.ravel(), minlength=N)
        R += np.bincount(A["pdofs"][:, sl].T.ravel(), weights=rp.ravel(), minlength=N)
        if not jacobian:
            continue
        At = np.asarray(Am)[:, :, sl].transpose(2, 3, 0, 1)  # (Ec, Q, nc, nc)
        DA = np.matmul(Dc, At) * wq[:, :, None, None]  # (Ec, Q, nlu, nc)
        left = DA.transpose(0, 2, 1, 3).reshape(Ec, nlu, Q * nc)
        right = Dc.transpose(0, 1, 3, 2).reshape(Ec, Q * nc, nlu)
        Kuu = np.matmul(left, right)  # (Ec, nlu, nlu), row = test function
        BD = np.einsum("eqic,ceq->eqi", Dc, np.asarray(B)[:, sl]) * wq[:, :, None]  # (Ec, Q, nlu)
        Kpu = np.matmul(psi.transpose(1, 0, 2), BD)  # (Ec, npr, nlu)
        vals = np.concatenate([Kuu.reshape(-1), Kpu.reshape(-1), np.transpose(Kpu, (0, 2, 1)).reshape(-1)])
        data += np.bincount(pattern["inverse"][chunk], weights=vals, minlength=data.size)
        if inv_kappa:
            pt = psi.transpose(1, 0, 2)
            Mpp = -inv_kappa * np.matmul(pt * wq[:, None, :], pt.transpose(0, 2, 1))  # (Ec, npr, npr)
            pdofs = A["pdofs"][:, sl].T
            pp_blocks.append((np.repeat(pdofs, npr, axis=1).ravel(), np.tile(pdofs, npr).ravel(), Mpp.ravel()))
    K = None
    if jacobian:
        K = sp.csr_matrix((data, pattern["indices"], pattern["indptr"]), shape=(N, N))
        K.has_sorted_indices = True
        if pp_blocks:
            r, c, v = (np.concatenate(t) for t in zip(*pp_blocks))
            K = (K + sp.csr_matrix((v, (r, c)), shape=(N, N))).tocsr()
    return K, R
