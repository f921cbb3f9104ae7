"""Property-based tests (hypothesis) of the public entry points over shapes, dtypes, memory
layouts, magnitudes, trajectory lists and noise parameters.

Properties, for every generated input:

* no panic (a Rust panic surfaces as a ``KoopfastError`` whose message starts with "internal
  error"), no hang (a watchdog dumps the stacks and exits), no crash;
* every exception is a ``KoopfastError`` subclass (or a ``TypeError`` for a wrong type) whose
  message names the argument at fault;
* no non-finite output without an error: every returned array is finite, or a
  ``NonFiniteError`` / ``NumericalError`` is raised;
* results do not depend on the memory layout or dtype of the inputs: Fortran, strided, negative
  stride, unaligned, byte-swapped, read-only and list inputs give bitwise the results of the
  C-contiguous float64 array of the same values (a float32 / int / bool input those of its
  values converted to float64);
* a batch equals the stacked single-point results, bitwise (``predict``, ``predict_lifted``,
  ``transform``, ``prediction_error``, ``prediction_std``, ``step_batch`` against ``step``), and a
  rollout equals repeated one-step predictions;
* a fit on a list of trajectories equals the fit on the same trajectories in another order up to
  rounding: the same number of pairs, ``G`` and ``A`` within the rounding of their sums, the
  predictions at the training points within a bound scaled by the condition number of ``G``.

The suite is bounded for CI: every test has a fixed example budget (``derandomize=True``, no
example database), problems have at most 4 coordinates, 35 features and 240 snapshots. Set
``KOOPFAST_PROPERTY_SCALE`` (default 1) to multiply the budgets, and ``KOOPFAST_PROPERTY_RANDOM=1``
for a fresh random search, for a longer local hunt.
"""

from __future__ import annotations

import faulthandler
import os
import re
import warnings
from dataclasses import dataclass

import koopfast as kf
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, note, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

_SCALE = float(os.environ.get("KOOPFAST_PROPERTY_SCALE", "1"))
#: KOOPFAST_PROPERTY_RANDOM=1: a fresh random search instead of the fixed CI examples.
_RANDOM = os.environ.get("KOOPFAST_PROPERTY_RANDOM", "") not in ("", "0")


def budget(n: int):
    """Settings of a property: ``n`` examples (times the scale), reproducible, no deadline."""
    return settings(
        max_examples=max(1, int(n * _SCALE)),
        deadline=None,
        derandomize=not _RANDOM,
        database=None,
        print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


@pytest.fixture(autouse=True)
def watchdog():
    """No hang: a test that runs past the limit dumps every thread's stack and ends the process
    (works even while the Rust core holds the thread without the GIL)."""
    faulthandler.dump_traceback_later(120 * max(1.0, _SCALE), exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.fixture(autouse=True)
def quiet():
    """The library's advisory warnings are expected on degenerate data; a numpy warning on the
    library's own paths is not silenced here (it would point at a silent overflow)."""
    with warnings.catch_warnings():
        for w in (
            kf.RankWarning,
            kf.RankChangeWarning,
            kf.DeconvolutionWarning,
            kf.ModalFallbackWarning,
        ):
            warnings.simplefilter("ignore", w)
        yield


# -- contract checks ------------------------------------------------------------------------------
#: Errors a well-formed call may raise: the data or the result cannot be represented.
NUMERIC = (kf.NonFiniteError, kf.NumericalError)


class Failed(Exception):
    """An outcome that is an error (kept so that outcomes compare)."""

    def __init__(self, exc: BaseException):
        super().__init__(f"{type(exc).__name__}: {exc}")
        self.exc = exc

    def __eq__(self, other):
        return (
            isinstance(other, Failed)
            and type(self.exc) is type(other.exc)
            and str(self.exc) == str(other.exc)
        )

    __hash__ = None


def check_exception(e: BaseException, names) -> None:
    """The exception contract: the koopfast family (or TypeError), no panic, names the argument."""
    msg = str(e)
    assert isinstance(e, (kf.KoopfastError, TypeError)), f"{type(e).__name__}: {msg}"
    assert "internal error" not in msg, f"a panic: {msg}"
    assert msg.strip(), f"{type(e).__name__} without a message"
    if names:
        pattern = r"(?<![A-Za-z0-9_])(" + "|".join(map(re.escape, names)) + r")(?![A-Za-z0-9_])"
        assert re.search(pattern, msg, flags=re.IGNORECASE), (
            f"the message names none of {names}: {type(e).__name__}: {msg}"
        )


def outcome(fn, names=(), allowed=NUMERIC):
    """Runs ``fn``: its result (finite arrays checked) or a ``Failed`` for an allowed error."""
    try:
        out = fn()
    except Exception as e:
        check_exception(e, names)
        assert isinstance(e, allowed), f"unexpected {type(e).__name__}: {e}"
        if currently_in_test_context():
            note(f"{type(e).__name__}: {e}")
            event(f"raised {type(e).__name__}")
        return Failed(e)
    assert_finite(out)
    return out


def assert_finite(out) -> None:
    if isinstance(out, (tuple, list)):
        for o in out:
            assert_finite(o)
    elif isinstance(out, np.ndarray) and out.dtype.kind in "fc":
        assert np.all(np.isfinite(out)), f"non-finite output without an error: {out}"


def same(a, b) -> bool:
    """Bitwise equality of outcomes (arrays, tuples of arrays, or the same error)."""
    if isinstance(a, Failed) or isinstance(b, Failed):
        return a == b
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same(a, b, what: str) -> None:
    assert same(a, b), f"{what} differ:\n{a}\n{b}"


def fit_state(m: kf.EDMDc) -> tuple:
    return (m.koopman_operator_, m.gram_, m.cross_, m.singular_values_, m.rank_, m.n_pairs_)


# -- input representations ------------------------------------------------------------------------
def _strided(a):
    big = np.zeros(tuple(2 * s + 1 for s in a.shape), dtype=a.dtype)
    view = big[tuple(slice(1, None, 2) for _ in a.shape)]
    view[...] = a
    return view


def _negative(a):
    return np.flip(np.flip(a).copy())


def _unaligned(a):
    buf = np.zeros(a.nbytes + 1, dtype=np.uint8)
    out = buf[1:].view(a.dtype).reshape(a.shape)
    out[...] = a
    assert not out.flags.aligned or a.size == 0 or a.itemsize == 1
    return out


def _readonly(a):
    b = a.copy()
    b.setflags(write=False)
    return b


def _swapped(a):
    return a.astype(a.dtype.newbyteorder())


LAYOUTS = {
    "C": np.ascontiguousarray,
    "F": np.asfortranarray,
    "strided": _strided,
    "negative": _negative,
    "unaligned": _unaligned,
    "readonly": _readonly,
    "swapped": _swapped,
    "list": lambda a: a.tolist(),
    "tuple": lambda a: tuple(map(tuple, a)) if a.ndim == 2 else tuple(a),
}


def _quiet_cast(f):
    def cast(v):
        with np.errstate(over="ignore", invalid="ignore"):
            return f(v)

    return cast


def _as_bool(v):
    return v > np.median(v) if v.size else v.astype(bool)


#: dtype -> values of that dtype made from float64 data (rounded, clipped into range).
DTYPES = {
    "float32": _quiet_cast(lambda v: v.astype(np.float32)),
    "float16": _quiet_cast(lambda v: v.astype(np.float16)),
    "int64": lambda v: np.round(np.clip(v * 8, -(2.0**62), 2.0**62)).astype(np.int64),
    "int32": lambda v: np.round(np.clip(v * 8, -(2.0**31), 2.0**31 - 1)).astype(np.int32),
    "uint8": lambda v: np.round(np.clip(np.abs(v) * 8, 0, 255)).astype(np.uint8),
    "int8": lambda v: np.round(np.clip(v * 8, -128, 127)).astype(np.int8),
    "bool": _as_bool,
}


# -- problems -------------------------------------------------------------------------------------
DICTS = ["poly1", "poly2", "poly3", "trig", "gauss", "thin_plate", "concat"]


def make_dictionary(name: str, nz: int, centers: np.ndarray) -> kf.Dictionary:
    if name == "poly1":
        return kf.Polynomial(1)
    if name == "poly2":
        return kf.Polynomial(2)
    if name == "poly3":
        return kf.Polynomial(3 if nz <= 3 else 2)
    if name == "trig":
        return kf.Trigonometric(angles=[0], multipliers=[nz - 1])
    if name == "gauss":
        return kf.RadialBasis(centers, kind="gaussian", epsilon=0.8)
    if name == "thin_plate":
        return kf.RadialBasis(centers, kind="thin_plate")
    return kf.Concat(kf.Polynomial(2), kf.Trigonometric(angles=[nz - 1]))


#: Magnitudes of the data: ordinary most often, then tiny, huge-but-finite and mixed.
SCALES = [1.0, 1.0, 1.0, 1.0, 1e-3, 1e3, 1e-150, 1e-300, 1e8, 1e100, 1e150, 1e300, "mixed"]


@dataclass
class Problem:
    nx: int
    nu: int
    xs: list  # float64 C-contiguous (T_k, nx)
    us: list  # (T_k, nu)
    dictionary: kf.Dictionary
    qx: np.ndarray  # query states (n, nx)
    qu: np.ndarray  # query inputs (n, nu)
    as_list: bool  # fit on the list (else on the one array)
    omit_u: bool = False  # an autonomous list fitted with U=None

    def fit_args(self, xs=None, us=None):
        xs = self.xs if xs is None else xs
        us = self.us if us is None else us
        if self.as_list:
            return xs, (None if self.omit_u else us)
        return xs[0], us[0]

    @property
    def n_pairs(self) -> int:
        return sum(max(len(x) - 1, 0) for x in self.xs)

    def fit(self, **kw):
        return kf.EDMDc(self.dictionary, **kw).fit(*self.fit_args())

    def __repr__(self):
        lens = [len(x) for x in self.xs]
        return (
            f"Problem(nx={self.nx}, nu={self.nu}, lengths={lens}, dictionary={self.dictionary!r}, "
            f"max|x|={max((np.abs(x).max() for x in self.xs if x.size), default=0):.3g}, "
            f"queries={len(self.qx)}, as_list={self.as_list}, omit_u={self.omit_u})"
        )


def _trajectory(rng, a, b, n, nx, nu):
    """A bounded nonlinear controlled system, so that the fit has some dynamics to find."""
    x = rng.uniform(-1, 1, nx)
    X, U = np.empty((n, nx)), np.empty((n, nu))
    for t in range(n):
        u = rng.uniform(-1, 1, nu)
        X[t], U[t] = x, u
        x = np.tanh(a @ x + b @ u) + 0.05 * rng.normal(size=nx)
    return X, U


@st.composite
def problems(draw, min_pairs: int = 1, scales=SCALES, dicts=DICTS, max_lengths=(240, 90)):
    nx = draw(st.integers(1, 3))
    nu = draw(st.integers(0, 4 - nx))
    nz = nx + nu
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n_traj = draw(st.integers(1, 4))
    single_max, multi_max = max_lengths
    if n_traj == 1:
        # Now and then a lone snapshot (no pair): integers(1, ...) alone favours its bound 1.
        lone = draw(st.integers(0, 9)) == 7
        lengths = [1 if lone else draw(st.integers(2, single_max))]
    else:
        lengths = draw(
            st.lists(
                # Now and then a single snapshot (no pair of its own).
                st.one_of(st.integers(2, multi_max), st.integers(2, multi_max), st.just(1)),
                min_size=n_traj,
                max_size=n_traj,
            )
        )
    if sum(max(n - 1, 0) for n in lengths) < min_pairs:
        lengths[0] = max(lengths[0], min_pairs + 1)
    a = rng.normal(size=(nx, nx))
    a *= draw(st.sampled_from([0.5, 0.95, 1.5])) / max(np.abs(np.linalg.eigvals(a)).max(), 1e-3)
    b = rng.normal(size=(nx, nu))
    xs, us = [], []
    for n in lengths:
        X, U = _trajectory(rng, a, b, n, nx, nu)
        xs.append(X)
        us.append(U)
    # Degenerate data: a constant state, or a trajectory repeated.
    special = draw(st.sampled_from(["none", "none", "none", "constant", "repeat", "zeros"]))
    if special == "constant":
        for X in xs:
            X[:, 0] = 0.25
    elif special == "repeat" and n_traj > 1:
        k = int(np.argmax(lengths))
        j = n_traj - 1 if k != n_traj - 1 else 0
        xs[j], us[j] = xs[k].copy(), us[k].copy()
    elif special == "zeros":
        for U in us:
            U[:] = 0.0
    scale = draw(st.sampled_from(scales))
    if scale == "mixed":
        col = np.array([draw(st.sampled_from([1e-8, 1e-3, 1.0, 1e3, 1e8])) for _ in range(nz)])
    else:
        col = np.full(nz, float(scale))
    xs = [np.ascontiguousarray(X * col[:nx]) for X in xs]
    us = [np.ascontiguousarray(U * col[nx:]) for U in us]
    n_q = draw(st.integers(1, 6))
    qx = rng.uniform(-1.2, 1.2, (n_q, nx)) * col[:nx]
    qu = rng.uniform(-1.2, 1.2, (n_q, nu)) * col[nx:]
    if draw(st.booleans()) and n_q > 1:
        # Far outside the data: large predictions may overflow (then an error is due).
        with np.errstate(over="ignore"):
            qx[-1] *= draw(st.sampled_from([1e3, 1e50, 1e200]))
    centers = rng.uniform(-1, 1, (draw(st.integers(1, 4)), nz)) * col
    d = make_dictionary(draw(st.sampled_from(dicts)), nz, centers)
    as_list = n_traj > 1 or draw(st.booleans())
    omit_u = as_list and nu == 0 and draw(st.booleans())
    return Problem(nx, nu, xs, us, d, qx, qu, as_list, omit_u)


FIT_NAMES = ("X", "U", "G", "K", "z", "x", "dictionary", "snapshot", "pairs", "features")
POINT_NAMES = ("x", "u", "z", "prediction", "dictionary", "state", "features", "values")


def fitted(p: Problem, **kw):
    """The fit of ``p``, or None when it rightly fails (no pair, non-finite features)."""
    allowed = NUMERIC + ((kf.NotEnoughDataError,) if p.n_pairs == 0 else ())
    m = outcome(lambda: p.fit(**kw), FIT_NAMES, allowed)
    if p.n_pairs == 0:
        assert isinstance(m, Failed) and isinstance(m.exc, kf.NotEnoughDataError)
    if isinstance(m, Failed):
        return None
    assert_finite(fit_state(m))
    assert m.n_pairs_ == p.n_pairs
    assert m.koopman_operator_.shape == (m.n_features_,) * 2
    return m


def queries(p: Problem):
    """The query points as (x, u) batch arguments (u None for an autonomous model)."""
    return p.qx, (p.qu if p.nu else None)


def single(p: Problem, i: int):
    return p.qx[i], (p.qu[i] if p.nu else None)


# -- fit and evaluation ---------------------------------------------------------------------------
@budget(1500)
@given(p=problems(min_pairs=0), alpha=st.sampled_from([None, None, 1e-6, 1.0]))
def test_fit_and_evaluate(p, alpha):
    note(repr(p))
    m = fitted(p, alpha=alpha)
    if m is None:
        return
    spec = outcome(lambda: (m.eigenvalues_, m.eigenvectors_, m.left_eigenvectors_), ("K",))
    x, u = queries(p)
    for name in ("predict", "predict_lifted", "transform"):
        f = getattr(m, name)
        batch = outcome(lambda f=f: f(x, u), POINT_NAMES)
        singles = [outcome(lambda f=f, i=i: f(*single(p, i)), POINT_NAMES) for i in range(len(x))]
        if isinstance(batch, Failed):
            assert any(isinstance(s, Failed) for s in singles), f"{name}: batch fails alone"
        else:
            width = {"predict": p.nx, "predict_lifted": p.nx + p.nu}.get(name, m.n_features_)
            assert batch.shape == (len(x), width)
            for i, s in enumerate(singles):
                assert_same(batch[i], s, f"{name} batch row {i} and single point")
        if name == "transform" and not isinstance(batch, Failed) and not isinstance(spec, Failed):
            outcome(lambda: m.eigenfunctions(x, u), POINT_NAMES)
    # A rollout is repeated one-step prediction.
    steps = p.qu if p.nu else np.zeros((len(p.qx), 0))
    sim = outcome(lambda: m.simulate(p.qx[0], steps), ("x0", "U", "rollout", "state"))
    if not isinstance(sim, Failed):
        assert sim.shape == (len(steps) + 1, p.nx)
        assert_same(sim[0], p.qx[0], "the rollout's start")
        for t in range(len(steps)):
            nxt = m.predict(sim[t], steps[t] if p.nu else None)
            assert_same(sim[t + 1], nxt, f"rollout step {t}")


@budget(500)
@given(
    p=problems(min_pairs=1),
    layout=st.sampled_from(sorted(LAYOUTS)),
    u_layout=st.sampled_from(sorted(LAYOUTS)),
)
def test_fit_is_invariant_to_layout(p, layout, u_layout):
    note(repr(p))
    ref = outcome(lambda: fit_state(p.fit()), FIT_NAMES)
    xs = [LAYOUTS[layout](x) for x in p.xs]
    us = [LAYOUTS[u_layout](u) for u in p.us]
    if p.as_list:
        # A list of trajectories given as a tuple, too.
        xs, us = tuple(xs), tuple(us)
    args = p.fit_args(xs, us)
    got = outcome(lambda: fit_state(kf.EDMDc(p.dictionary).fit(*args)), FIT_NAMES)
    assert_same(got, ref, f"fits on {layout} / {u_layout} and C-contiguous data")


@budget(500)
@given(
    p=problems(min_pairs=1, scales=[1.0, 1e-3, 1e3, 1e100]), dtype=st.sampled_from(sorted(DTYPES))
)
def test_fit_is_invariant_to_dtype(p, dtype):
    note(repr(p))
    cast = DTYPES[dtype]
    xs = [cast(x) for x in p.xs]
    us = [cast(u) for u in p.us]
    ref = outcome(
        lambda: fit_state(
            kf.EDMDc(p.dictionary).fit(
                *p.fit_args([x.astype(np.float64) for x in xs], [u.astype(np.float64) for u in us])
            )
        ),
        FIT_NAMES,
    )
    got = outcome(lambda: fit_state(kf.EDMDc(p.dictionary).fit(*p.fit_args(xs, us))), FIT_NAMES)
    assert_same(got, ref, f"fits on {dtype} data and on its values as float64")


def _query_calls(m, sens, est, single: bool):
    """name -> callable(x, u) of every point-wise entry point, single and batch."""
    calls = {
        "predict": m.predict,
        "predict_lifted": m.predict_lifted,
        "transform": m.transform,
    }
    if sens is not None:
        calls["prediction_error"] = sens.prediction_error
        calls["prediction_std"] = sens.prediction_std
        calls["prediction_error_h3"] = lambda x, u: sens.prediction_error(x, u, horizon=3)
    if est is not None:
        calls["step"] = lambda x, u: est.step(x, u) if np.ndim(x) == 1 else est.step_batch(x, u)
        if single:
            calls["corrected"] = est.corrected
    return calls


@budget(400)
@given(
    p=problems(min_pairs=20, scales=[1.0, 1e-3, 1e3]),
    layout=st.sampled_from(sorted(LAYOUTS)),
    dtype=st.sampled_from(["float64", *sorted(DTYPES)]),
    batch=st.booleans(),
)
def test_queries_are_invariant_to_layout_and_dtype(p, layout, dtype, batch):
    note(repr(p))
    m = fitted(p)
    if m is None:
        return
    sens = outcome(
        lambda: kf.NoiseSensitivity(
            m, kf.UniformNoise(0.0, 0.01), "second_order", n_samples=3, random_state=1
        ),
        ("noise", "G", "K"),
    )
    sens = None if isinstance(sens, Failed) else sens
    est = None if sens is None else outcome(lambda: sens.online(), ("K", "online"))
    est = None if isinstance(est, Failed) else est
    cast = (lambda v: v) if dtype == "float64" else DTYPES[dtype]
    qx, qu = cast(p.qx), cast(p.qu)
    if not batch:
        qx, qu = qx[0], qu[0]
    x64, u64 = qx.astype(np.float64), qu.astype(np.float64)
    x_in, u_in = LAYOUTS[layout](qx), LAYOUTS[layout](qu)
    for name, f in _query_calls(m, sens, est, not batch).items():
        uu_ref = u64 if p.nu or name in ("step", "corrected") else None
        uu_in = u_in if p.nu or name in ("step", "corrected") else None
        ref = outcome(lambda f=f, uu=uu_ref: f(x64, uu), POINT_NAMES, NUMERIC + (kf.KoopfastError,))
        got = outcome(lambda f=f, uu=uu_in: f(x_in, uu), POINT_NAMES, NUMERIC + (kf.KoopfastError,))
        assert_same(got, ref, f"{name} on {layout} {dtype} and on float64 C-contiguous points")


@budget(400)
@given(p=problems(min_pairs=1, scales=[1.0, 1.0, 1e-3, 1e3, "mixed"]), data=st.data())
def test_fit_on_reordered_trajectories(p, data):
    """The sums of ``G`` and ``A`` run over the trajectories in their order, so another order
    rounds differently: checked is that the pair count and rank agree, that ``G`` and ``A`` agree
    within ``8 M eps max|G|`` entrywise (the rounding of a sum of M products), and that the
    predictions at the training points agree within ``1e3 eps cond(G)`` of their scale when ``G``
    is well conditioned (``cond(G) < 1e8``, so that the truncated pseudo-inverse keeps the same
    directions)."""
    note(repr(p))
    perm = data.draw(st.permutations(range(len(p.xs))))
    m1 = fitted(p)
    if m1 is None:
        return
    p2 = Problem(
        p.nx,
        p.nu,
        [p.xs[k] for k in perm],
        [p.us[k] for k in perm],
        p.dictionary,
        p.qx,
        p.qu,
        True,
    )
    m2 = fitted(p2)
    assert m2 is not None, "the fit fails in another order of the trajectories"
    assert m1.n_pairs_ == m2.n_pairs_
    eps = np.finfo(float).eps
    for a, b in ((m1.gram_, m2.gram_), (m1.cross_, m2.cross_)):
        tol = 8 * max(m1.n_pairs_, 1) * eps * max(np.abs(m1.gram_).max(), np.finfo(float).tiny)
        assert np.abs(a - b).max() <= tol, (np.abs(a - b).max(), tol)
    sv = m1.singular_values_
    cond = sv[0] / sv[-1] if sv[-1] > 0 else np.inf
    note(f"cond(G) = {cond:.3g}")
    event("predictions compared" if cond < 1e8 else "ill-conditioned G: sums compared only")
    if cond < 1e8:
        assert m1.rank_ == m2.rank_
        xs = np.vstack(p.xs)
        us = np.vstack(p.us)
        u = us if p.nu else None
        y1, y2 = m1.predict_lifted(xs, u), m2.predict_lifted(xs, u)
        scale = max(np.abs(y1).max(), np.abs(np.hstack([xs, us])).max())
        assert np.abs(y1 - y2).max() <= 1e3 * eps * cond * scale, (
            np.abs(y1 - y2).max(),
            cond,
            scale,
        )


# -- noise models ---------------------------------------------------------------------------------
_finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
_level = st.one_of(
    st.sampled_from([0.0, 1e-300, 1e-12, 1e-3, 0.1, 1.0, 1e3, 1e150]),
    st.floats(0, 10, allow_nan=False, allow_infinity=False),
)


@st.composite
def noises(draw, n: int):
    """A noise model on ``n`` coordinates (or one entry, broadcast)."""
    kind = draw(
        st.sampled_from(
            ["uniform", "uniform_degenerate", "gaussian", "gaussian_zero", "sampled", "sampled_one"]
        )
    )
    width = draw(st.sampled_from([1, n]))
    vec = st.lists(_level, min_size=width, max_size=width).map(np.array)
    if kind == "uniform":
        low = draw(vec) * draw(st.sampled_from([0.0, -0.5, -1.0]))
        return kf.UniformNoise(low, low + draw(vec))
    if kind == "uniform_degenerate":
        low = draw(vec)
        return kf.UniformNoise(low, low.copy())
    if kind == "gaussian":
        return kf.GaussianNoise(draw(vec) * draw(st.sampled_from([0.0, 1.0, -1.0])), draw(vec))
    if kind == "gaussian_zero":
        return kf.GaussianNoise(draw(vec), 0.0)
    s = draw(st.integers(1, 1 if kind == "sampled_one" else 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return kf.SampledNoise(rng.normal(size=(s, n)) * draw(_level))


@budget(500)
@given(
    kind=st.sampled_from(["uniform", "gaussian", "sampled"]),
    a=st.lists(st.floats(-1e300, 1e300), min_size=1, max_size=4),
    b=st.lists(st.floats(0, 1e300), min_size=1, max_size=4),
    n=st.integers(1, 4),
)
def test_noise_models(kind, a, b, n):
    """Finite parameters give a model with finite moments, or an error naming the parameters:
    a ``ShapeError`` when the parameters do not broadcast, a ``NonFiniteError`` when the bounds or
    the moments overflow. Uniform noise on ``[a, a + b]`` (degenerate for b = 0), Gaussian noise of
    mean ``a`` and deviation ``b`` (b = 0 included), sampled noise of rows built from both."""
    a, b = np.array(a), np.array(b)
    names = {"uniform": ("low", "high"), "gaussian": ("mean", "std"), "sampled": ("samples",)}
    names = names[kind]

    def make():
        if kind == "uniform":
            return kf.UniformNoise(a, (a if a.size == b.size else a.max()) + b)
        if kind == "gaussian":
            return kf.GaussianNoise(a, b)
        return kf.SampledNoise(a[:, None] + b[:1] * np.arange(n))

    with np.errstate(over="ignore"):
        nm = outcome(make, names, (kf.ShapeError, kf.NonFiniteError))
    broadcast = kind == "sampled" or a.size == b.size or 1 in (a.size, b.size)
    if isinstance(nm, Failed):
        assert isinstance(nm.exc, kf.NonFiniteError) == broadcast, nm
        return
    assert broadcast
    assert_finite((nm.mean, nm.covariance))
    assert nm.mean.shape == (nm.nx,) and nm.covariance.shape == (nm.nx, nm.nx)
    draws = outcome(lambda: nm.sample(3, rng=0), names, ())
    assert draws.shape == (3, nm.nx)


# -- sensitivities and the online estimator -------------------------------------------------------
ESTIMATORS = ["first_order", "second_order", "deconvolved"]
SENS_NAMES = (
    "noise",
    "G",
    "K",
    "n_samples",
    "n_blocks",
    "dictionary",
    "covariance",
    "mean",
    "estimator",
    "jackknife",
    "blocks",
    "pairs",
    "ensemble",
    "Gram",
    "delta",
)


@st.composite
def sensitivity_problems(draw):
    p = draw(
        problems(
            min_pairs=2,
            scales=[1.0, 1.0, 1.0, 1e-3, 1e3, 1e-150, 1e100, "mixed"],
            max_lengths=(160, 60),
        )
    )
    on_inputs = p.nu > 0 and draw(st.booleans())
    noise = draw(noises(p.nx + (p.nu if on_inputs else 0)))
    opts = dict(
        estimator=draw(st.sampled_from(ESTIMATORS)),
        n_samples=draw(st.integers(0, 5)),
        n_blocks=draw(st.sampled_from([1, 2, 3, 20])),
        random_state=draw(st.integers(0, 2**63 - 1)),
        gap_tol=draw(st.sampled_from([0.0, 1e-8, 1e-3])),
        on_inputs=on_inputs,
    )
    return p, noise, opts


@budget(1500)
@given(case=sensitivity_problems(), horizon=st.integers(1, 40), n_modes=st.integers(1, 40))
def test_sensitivity(case, horizon, n_modes):
    p, noise, opts = case
    note(repr(p))
    note(f"noise {noise!r}, {opts}")
    m = fitted(p)
    if m is None:
        return
    sens = outcome(lambda: kf.NoiseSensitivity(m, noise, **opts), SENS_NAMES)
    if isinstance(sens, Failed):
        return
    q, nz = m.n_features_, p.nx + p.nu
    assert sens.estimator_ in ESTIMATORS
    if opts["estimator"] != "deconvolved":
        assert sens.estimator_ == opts["estimator"] and sens.fallback_reason_ is None
    elif sens.estimator_ != "deconvolved":
        assert sens.fallback_reason_
    assert_finite((sens.delta_koopman_, sens.clean_koopman_, sens.ensemble_))
    assert sens.delta_koopman_.shape == (q, q)
    assert sens.ensemble_.shape[1:] == (q, nz)
    x, u = queries(p)
    names = POINT_NAMES + ("horizon", "n_modes", "K", "power", "error", "modal", "eigenvalues")
    n_modes = min(n_modes, q)
    for method, kw in (
        ("direct", {}),
        ("direct", {"horizon": horizon}),
        ("modal", {}),
        ("modal", {"horizon": horizon}),
        ("modal", {"n_modes": n_modes}),
    ):
        allowed = NUMERIC
        if method == "modal" and "n_modes" in kw:
            allowed += (kf.NearRepeatedEigenvaluesError,)
            if n_modes < q and kw.get("horizon", 1) > 1:
                allowed += (kf.KoopfastError,)
        d = outcome(lambda method=method, kw=kw: sens.error_matrix(method, **kw), names, allowed)
        err = outcome(
            lambda method=method, kw=kw: sens.prediction_error(x, u, method=method, **kw),
            names,
            allowed,
        )
        if isinstance(d, Failed):
            assert isinstance(err, Failed), "prediction_error without its error matrix"
            continue
        assert d.shape == (q, nz)
        if isinstance(err, Failed):
            continue
        assert err.shape == (len(x), p.nx)
        for i in range(len(x)):
            e1 = outcome(
                lambda i=i, method=method, kw=kw: sens.prediction_error(
                    *single(p, i), method=method, **kw
                ),
                names,
                allowed,
            )
            if not isinstance(e1, Failed):
                assert_same(err[i], e1, f"{method} {kw} prediction_error row {i}")
        # error(z) = Psi(z) D, up to the rounding of the product.
        psi = m.transform(x, u)
        ref = psi @ d[:, : p.nx]
        tol = 64 * np.finfo(float).eps * (np.abs(psi) @ np.abs(d[:, : p.nx]))
        assert np.all(np.abs(err - ref) <= tol + np.finfo(float).tiny), (method, kw)
    std = outcome(lambda: sens.prediction_std(x, u), POINT_NAMES)
    if not isinstance(std, Failed):
        assert np.all(std >= 0)
        for i in range(len(x)):
            s1 = outcome(lambda i=i: sens.prediction_std(*single(p, i)), POINT_NAMES)
            if not isinstance(s1, Failed):
                assert_same(std[i], s1, f"prediction_std row {i}")
    corrected = outcome(lambda: sens.corrected_model(), ("K",))
    if not isinstance(corrected, Failed):
        assert_same(corrected.koopman_operator_, sens.clean_koopman_, "the corrected model's K")
    xb, ub = p.qx, p.qu
    for outputs in ("state", "all"):
        est = outcome(lambda outputs=outputs: sens.online(outputs), ("online", "K", "coefficients"))
        if isinstance(est, Failed):
            continue
        k = p.nx if outputs == "state" else nz
        batch = outcome(lambda est=est: est.step_batch(xb, ub), POINT_NAMES)
        steps = [
            outcome(lambda est=est, i=i: est.step(xb[i], ub[i]), POINT_NAMES)
            for i in range(len(xb))
        ]
        if isinstance(batch, Failed):
            assert any(isinstance(s, Failed) for s in steps), "step_batch fails alone"
        else:
            assert all(b.shape == (len(xb), k) for b in batch)
            for i, s in enumerate(steps):
                assert_same(tuple(b[i] for b in batch), s, f"step_batch row {i} and step")
        for i, s in enumerate(steps):
            c = outcome(lambda est=est, i=i: est.corrected(xb[i], ub[i]), POINT_NAMES)
            if isinstance(s, Failed):
                assert isinstance(c, Failed)
                continue
            assert_same(c, s[0] - s[1], f"corrected at point {i} and pred - err")
            # The step agrees with the offline model up to the rounding of the product.
            ref = m.predict_lifted(xb[i], ub[i] if p.nu else None)[:k]
            psi = m.transform(xb[i], ub[i] if p.nu else None)
            kb = m.koopman_operator_[:, m.selection_[:k]]
            tol = 64 * np.finfo(float).eps * (np.abs(psi) @ np.abs(kb)) + np.finfo(float).tiny
            assert np.all(np.abs(s[0] - ref) <= tol)


@budget(200)
@given(
    p=problems(min_pairs=10, scales=[1.0, 1e-3, 1e3], dicts=["poly2", "trig", "gauss", "concat"]),
    n=st.sampled_from([0, 1, 63, 64, 65, 255, 256, 257, 700]),
    split=st.integers(0, 700),
    seed=st.integers(0, 2**32 - 1),
)
def test_large_batches(p, n, split, seed):
    """Batches past the sizes where the binding releases the GIL (64 rows) and the online
    estimator goes parallel (256-row chunks): a batch equals its two halves stacked, and sampled
    rows equal the single-point results, bitwise."""
    note(repr(p))
    m = fitted(p)
    if m is None:
        return
    sens = outcome(
        lambda: kf.NoiseSensitivity(
            m, kf.GaussianNoise(0.0, 0.01), "second_order", n_samples=4, random_state=seed
        ),
        SENS_NAMES,
    )
    if isinstance(sens, Failed):
        return
    est = sens.online("all")
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, p.nx)) * np.abs(p.qx).max(axis=0)
    u = rng.uniform(-1, 1, (n, p.nu)) * (np.abs(p.qu).max(axis=0) if p.nu else 1.0)
    uu = u if p.nu else None
    split = min(split, n)
    rows = sorted({0, n // 2, n - 1} & set(range(n)))
    calls = {
        "predict": (
            lambda a, b: m.predict(a, b),
            lambda i: m.predict(x[i], u[i] if p.nu else None),
        ),
        "transform": (
            lambda a, b: m.transform(a, b),
            lambda i: m.transform(*single_at(x, u, p, i)),
        ),
        "prediction_error": (
            lambda a, b: sens.prediction_error(a, b, horizon=2),
            lambda i: sens.prediction_error(*single_at(x, u, p, i), horizon=2),
        ),
        "prediction_std": (
            lambda a, b: sens.prediction_std(a, b),
            lambda i: sens.prediction_std(*single_at(x, u, p, i)),
        ),
        "step_batch": (
            lambda a, b: est.step_batch(a, b if p.nu else u[: len(a)]),
            lambda i: est.step(x[i], u[i]),
        ),
    }
    for name, (batch, one) in calls.items():
        whole = outcome(lambda batch=batch: batch(x, uu), POINT_NAMES)
        if isinstance(whole, Failed):
            continue
        parts = [
            outcome(lambda batch=batch, sl=sl: batch(x[sl], uu[sl] if p.nu else None), POINT_NAMES)
            for sl in (slice(0, split), slice(split, n))
        ]
        stacked = tuple(
            np.concatenate(c)
            for c in zip(*(q if isinstance(q, tuple) else (q,) for q in parts), strict=True)
        )
        assert_same(whole if isinstance(whole, tuple) else (whole,), stacked, f"{name} halves")
        for i in rows:
            got = tuple(w[i] for w in whole) if isinstance(whole, tuple) else whole[i]
            assert_same(got, outcome(lambda one=one, i=i: one(i), POINT_NAMES), f"{name} row {i}")


def single_at(x, u, p, i):
    return x[i], (u[i] if p.nu else None)


@budget(250)
@given(
    p=problems(min_pairs=10, scales=[1.0, 1e-3, 1e3], max_lengths=(120, 50)),
    layout=st.sampled_from(sorted(LAYOUTS)),
    dtype=st.sampled_from(["float64", "float32", "int64", "bool"]),
    kind=st.sampled_from(["uniform", "gaussian", "sampled"]),
    estimator=st.sampled_from(ESTIMATORS),
)
def test_noise_and_perturbations_are_invariant_to_layout_and_dtype(
    p, layout, dtype, kind, estimator
):
    """Noise parameters and ``delta_koopman``'s perturbations given in another layout or dtype
    give bitwise the results of the float64 C-contiguous values."""
    note(repr(p))
    m = fitted(p)
    if m is None:
        return
    cast = (lambda v: v) if dtype == "float64" else DTYPES[dtype]
    rng = np.random.default_rng(len(p.xs[0]))
    a = cast(np.abs(rng.normal(size=(6, p.nx))) * 0.01 * (1 if dtype.startswith("float") else 100))
    lo, hi = np.minimum(a[0], a[1]), np.maximum(a[0], a[1])

    def run(conv):
        def make():
            if kind == "sampled":
                return kf.SampledNoise(conv(a))
            if kind == "uniform":
                return kf.UniformNoise(conv(lo), conv(hi))
            return kf.GaussianNoise(conv(lo), conv(hi))

        nm = outcome(make, ("samples", "low", "high", "mean", "std"))
        if isinstance(nm, Failed):
            return nm
        sens = outcome(
            lambda: kf.NoiseSensitivity(m, nm, estimator, n_samples=2, random_state=3), SENS_NAMES
        )
        if isinstance(sens, Failed):
            return sens
        return (nm.mean, nm.covariance, sens.delta_koopman_, sens.ensemble_)

    assert_same(
        run(LAYOUTS[layout]),
        run(lambda v: np.ascontiguousarray(v, dtype=np.float64)),
        f"{kind} noise from {layout} {dtype} parameters and from float64",
    )
    dx = [cast(rng.normal(size=x.shape) * 1e-3) for x in p.xs]
    ref = outcome(lambda: kf.delta_koopman(m, [d.astype(np.float64) for d in dx]), ("dX",))
    got = outcome(lambda: kf.delta_koopman(m, [LAYOUTS[layout](d) for d in dx]), ("dX",))
    assert_same(got, ref, f"delta_koopman of {layout} {dtype} and float64 perturbations")


# -- hostile arguments ----------------------------------------------------------------------------
#: Values of the wrong type: refusing them is required (numpy would convert some silently:
#: complex numbers lose their imaginary part, dates become day counts, strings are parsed).
WRONG_TYPE: list = []


def wrong(v):
    WRONG_TYPE.append(v)
    return v


ARRAYS = [
    None,
    wrong("abc"),
    wrong(b"\x00\x01"),
    wrong(object()),
    wrong({"a": 1}),
    1.5,
    True,
    wrong([[1.0, 2.0], [3.0]]),  # ragged
    np.zeros((2, 2, 2)),
    np.zeros((0, 2)),
    np.zeros((4, 7)),
    np.zeros(7),
    np.full((4, 2), np.nan),
    np.full((4, 2), np.inf),
    wrong(np.array([[1 + 1j, 0.0]] * 4)),
    wrong([[1 + 1j, 0.0]] * 4),
    wrong([np.complex128(1 + 1j), 0.5]),  # a numpy complex scalar converts with a warning only
    [True, 2.0],
    wrong(np.array([["a", "b"]] * 4)),
    wrong(np.array([["1", "2"]] * 4)),
    np.array([[None, 1.0]] * 4, dtype=object),
    wrong(np.array(["2020-01-01"] * 4, dtype="datetime64[D]").reshape(2, 2)),
    wrong(np.ones((2, 2), dtype="timedelta64[s]")),
    np.full((4, 2), 1e300),
    [[2**70, 1]] * 4,
]
COUNTS = [
    -1,
    0,
    1,
    2.5,
    1.0,
    True,
    2**31 + 1,
    2**64,
    2**70,
    -(2**70),
    "3",
    None,
    np.int64(-1),
    np.uint64(2**64 - 1),
    float("nan"),
    1e9,
    1j,
    [3],
    np.array(3),
]
#: Horizons: as COUNTS, without the ones that take minutes (the direct power sum and the modal
#: path run in O(horizon) time; issue 9 item 2).
HORIZONS = [h for h in COUNTS if not (isinstance(h, int) and 10**4 < h <= 2**63)] + [10**4]
REALS = [
    float("nan"),
    float("inf"),
    -float("inf"),
    -1.0,
    0.0,
    -0.0,
    "0.1",
    None,
    1j,
    [0.1],
    True,
    2**70,
    1e308,
    1e-320,
    np.float32(0.5),
    np.array(0.5),
]
WORDS = ["bogus", "", None, 3, b"direct", "DIRECT", ["direct"], "modal "]
SEEDS = [
    -1,
    2**63,
    2**70,
    1.5,
    "seed",
    object(),
    None,
    True,
    np.random.SeedSequence(5),
    np.random.default_rng(0),
    np.int8(-3),
]
NOISES = [
    None,
    0.1,
    "uniform",
    kf.UniformNoise(0, [0.1, 0.1, 0.1, 0.1]),
    kf.GaussianNoise([0, 0], [0.1, 0.2]),
    kf.SampledNoise(np.zeros((3, 5))),
    kf.UniformNoise(0.0, 1e150),
]


def _fixture_problem():
    rng = np.random.default_rng(5)
    X, U = _trajectory(rng, np.diag([0.9, 0.5]), np.ones((2, 1)), 120, 2, 1)
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    sens = kf.NoiseSensitivity(
        m, kf.UniformNoise(0.0, 0.01), "second_order", n_samples=3, random_state=0
    )
    return X, U, m, sens, sens.online()


_FIXTURE = []


def fixture_problem():
    if not _FIXTURE:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _FIXTURE.append(_fixture_problem())
    return _FIXTURE[0]


def _entries():
    """(entry point, the argument replaced, its pool, call(value) -> result)."""
    X, U, m, sens, est = fixture_problem()
    x, u = X[:4], U[:4]
    fit = lambda **kw: kf.EDMDc(kf.Polynomial(2), **kw).fit(X, U)  # noqa: E731
    ns = lambda **kw: kf.NoiseSensitivity(  # noqa: E731
        m,
        kw.pop("noise", kf.UniformNoise(0.0, 0.01)),
        **{"estimator": "second_order", "n_samples": 2, **kw},
    )
    return [
        ("EDMDc.fit", "X", ARRAYS, lambda v: kf.EDMDc(kf.Polynomial(2)).fit(v, U[:4])),
        ("EDMDc.fit", "U", ARRAYS, lambda v: kf.EDMDc(kf.Polynomial(2)).fit(X[:4], v)),
        ("EDMDc.fit list", "X", ARRAYS, lambda v: kf.EDMDc(kf.Polynomial(2)).fit([X, v], [U, U])),
        ("EDMDc", "rcond", REALS, lambda v: fit(rcond=v)),
        ("EDMDc", "alpha", REALS, lambda v: fit(alpha=v)),
        ("EDMDc", "dictionary", [None, "poly", 3, kf.EDMDc()], lambda v: kf.EDMDc(v).fit(X, U)),
        ("Polynomial", "degree", COUNTS, lambda v: kf.EDMDc(kf.Polynomial(v)).fit(x, u)),
        (
            "Trigonometric",
            "angles",
            [[0], [5], [-1], [0, 0], [1.0], "0", None, 3, [2**64], [True]],
            lambda v: kf.EDMDc(kf.Trigonometric(angles=v)).fit(X, U),
        ),
        (
            "Trigonometric",
            "multipliers",
            [[0], [5], [-1], [0, 0], [1.5], "0", None, [2**64]],
            lambda v: kf.EDMDc(kf.Trigonometric(angles=[0], multipliers=v)).fit(X, U),
        ),
        (
            "RadialBasis",
            "centers",
            ARRAYS,
            lambda v: kf.EDMDc(kf.RadialBasis(v, kind="gaussian")).fit(X, U),
        ),
        (
            "RadialBasis",
            "kind",
            WORDS,
            lambda v: kf.EDMDc(kf.RadialBasis(np.zeros((2, 3)), kind=v)).fit(X, U),
        ),
        (
            "RadialBasis",
            "epsilon",
            REALS,
            lambda v: kf.EDMDc(kf.RadialBasis(np.zeros((2, 3)), "gaussian", v)).fit(X, U),
        ),
        ("predict", "x", ARRAYS, lambda v: m.predict(v, u)),
        ("predict", "u", ARRAYS, lambda v: m.predict(x, v)),
        ("predict_lifted", "x", ARRAYS, lambda v: m.predict_lifted(v, u)),
        ("transform", "x", ARRAYS, lambda v: m.transform(v, None)),
        ("simulate", "x0", ARRAYS, lambda v: m.simulate(v, u)),
        ("simulate", "U", ARRAYS, lambda v: m.simulate(x[0], v)),
        ("score", "X", ARRAYS, lambda v: m.score(v, U[:4])),
        ("with_koopman_operator", "koopman_operator", ARRAYS, m.with_koopman_operator),
        ("EDMDc.prediction_error", "delta_koopman", ARRAYS, lambda v: m.prediction_error(x, u, v)),
        ("NoiseSensitivity", "noise", NOISES, lambda v: ns(noise=v)),
        ("NoiseSensitivity", "estimator", WORDS, lambda v: ns(estimator=v)),
        ("NoiseSensitivity", "n_samples", COUNTS, lambda v: ns(n_samples=v)),
        ("NoiseSensitivity", "n_blocks", COUNTS, lambda v: ns(estimator="deconvolved", n_blocks=v)),
        ("NoiseSensitivity", "random_state", SEEDS, lambda v: ns(random_state=v)),
        ("NoiseSensitivity", "gap_tol", REALS, lambda v: ns(gap_tol=v)),
        (
            "NoiseSensitivity",
            "model",
            [None, kf.EDMDc(), "m", m.model_],
            lambda v: kf.NoiseSensitivity(v, kf.UniformNoise(0.0, 0.01)),
        ),
        ("UniformNoise", "low", REALS + ARRAYS, lambda v: kf.UniformNoise(v, 1.0)),
        ("UniformNoise", "high", REALS + ARRAYS, lambda v: kf.UniformNoise(0.0, v)),
        ("GaussianNoise", "mean", REALS + ARRAYS, lambda v: kf.GaussianNoise(v, 1.0)),
        ("GaussianNoise", "std", REALS + ARRAYS, lambda v: kf.GaussianNoise(0.0, v)),
        ("SampledNoise", "samples", REALS + ARRAYS, kf.SampledNoise),
        ("paper_uniform", "c", REALS, lambda v: kf.paper_uniform(v, [1.0, 2.0])),
        ("paper_uniform", "scale", REALS + ARRAYS, lambda v: kf.paper_uniform(0.1, v)),
        ("add_noise", "X", ARRAYS, lambda v: kf.add_noise(v, kf.UniformNoise(0, 1), rng=0)),
        ("add_noise", "rng", SEEDS, lambda v: kf.add_noise(X, kf.UniformNoise(0, 1), rng=v)),
        ("error_matrix", "method", WORDS, lambda v: sens.error_matrix(v)),
        ("error_matrix", "n_modes", COUNTS, lambda v: sens.error_matrix("modal", v)),
        ("error_matrix", "horizon", HORIZONS, lambda v: sens.error_matrix("direct", None, v)),
        ("error_matrix modal", "horizon", HORIZONS, lambda v: sens.error_matrix("modal", None, v)),
        ("prediction_error", "x", ARRAYS, lambda v: sens.prediction_error(v, u)),
        ("prediction_error", "u", ARRAYS, lambda v: sens.prediction_error(x, v)),
        ("prediction_error", "horizon", HORIZONS, lambda v: sens.prediction_error(x, u, horizon=v)),
        (
            "prediction_error",
            "n_modes",
            COUNTS,
            lambda v: sens.prediction_error(x, u, method="modal", n_modes=v),
        ),
        ("prediction_std", "x", ARRAYS, lambda v: sens.prediction_std(v, u)),
        ("online", "outputs", WORDS, lambda v: sens.online(v)),
        ("online", "method", WORDS, lambda v: sens.online("state", v)),
        ("online", "n_modes", COUNTS, lambda v: sens.online("state", "modal", v)),
        ("eigen_tensors", "max_q", COUNTS, sens.eigen_tensors),
        ("delta_koopman", "dX", ARRAYS, lambda v: kf.delta_koopman(m, v)),
        ("delta_koopman", "dU", ARRAYS, lambda v: kf.delta_koopman(m, np.zeros_like(X), v)),
        ("step", "x", ARRAYS, lambda v: est.step(v, u[0])),
        ("step", "u", ARRAYS, lambda v: est.step(x[0], v)),
        ("corrected", "x", ARRAYS, lambda v: est.corrected(v, u[0])),
        ("step_batch", "x", ARRAYS, lambda v: est.step_batch(v, u)),
        ("step_batch", "u", ARRAYS, lambda v: est.step_batch(x, v)),
        ("GramAccumulator", "nx", COUNTS, lambda v: kf.GramAccumulator(kf.EDMDc(), v, 1)),
        ("GramAccumulator", "nu", COUNTS, lambda v: kf.GramAccumulator(kf.EDMDc(), 2, v)),
        (
            "GramAccumulator.add",
            "X",
            ARRAYS,
            lambda v: kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1).add(v, U[:4]),
        ),
    ]


#: Words a message may use for an argument instead of its name.
ALIASES = {
    "X": ("X", "X[1]", "states", "state", "trajectory", "snapshots", "z", "nx", "data"),
    "U": ("U", "inputs", "trajectory", "snapshots", "z", "nu", "data"),
    "x": ("x", "z", "state"),
    "u": ("u", "z", "input"),
    "x0": ("x0",),
    "koopman_operator": ("koopman_operator", "K"),
    "delta_koopman": ("delta_koopman", "dK"),
    "dX": ("dX", "dX[0]"),
    "dU": ("dU", "dU[0]"),
    "centers": ("centers",),
    "dictionary": ("dictionary",),
    "noise": ("noise",),
    "samples": ("samples",),
    "model": ("model", "EDMDc"),
}

ENTRIES = _entries()


def _hostile(entry, arg, pool, call) -> list[str]:
    """The values of ``pool`` for which ``call`` breaks the contract, with what went wrong."""
    names = ALIASES.get(arg, (arg,))
    bad = []
    for value in pool:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always", np.exceptions.ComplexWarning)
            try:
                with np.errstate(over="ignore", invalid="ignore"):
                    out = outcome(lambda v=value: call(v), names, (kf.KoopfastError, TypeError))
            except AssertionError as e:
                bad.append(f"{arg}={value!r}: {str(e).splitlines()[0]}")
                continue
        if any(issubclass(w.category, np.exceptions.ComplexWarning) for w in seen):
            bad.append(f"{arg}={value!r}: an imaginary part was dropped")
        elif any(value is w for w in WRONG_TYPE) and not isinstance(out, Failed):
            bad.append(f"{arg}={value!r}: a wrong type was accepted")
    return bad


@pytest.mark.parametrize("entry", ENTRIES, ids=[f"{e[0]}-{e[1]}" for e in ENTRIES])
def test_hostile_arguments(entry):
    """One bad argument at a time (every value of its pool), everything else valid: the call
    succeeds with finite results, or raises a ``KoopfastError`` subclass or a ``TypeError`` whose
    message names the argument; a value of the wrong type is never accepted, and no imaginary
    part is dropped."""
    bad = _hostile(*entry)
    assert not bad, f"{entry[0]}:\n" + "\n".join(bad)


# -- regressions: the bugs this suite found, minimized --------------------------------------------
def _hex(values) -> np.ndarray:
    return np.array([[float.fromhex(v)] for v in values])


@pytest.mark.parametrize(
    "make",
    [
        lambda: kf.UniformNoise(0.0, 1.35e154),  # variance (high - low)^2 / 12 overflows
        lambda: kf.GaussianNoise(0.0, 1e155),
        lambda: kf.SampledNoise([[1e308], [1e308]]),  # the sample mean overflows
        lambda: kf.SampledNoise([[1e200], [-1e200]]),
    ],
)
def test_regression_noise_moments_overflow(make):
    with pytest.raises(kf.NonFiniteError, match="overflows"):
        make()


def _complex_calls():
    X, U, m, sens, est = fixture_problem()
    c2, c1 = np.array([[1 + 1j, 0.5]] * 4), np.array([1 + 1j, 0.5])
    return {
        "fit X": lambda: kf.EDMDc(kf.Polynomial(2)).fit(c2, U[:4]),
        "fit U": lambda: kf.EDMDc(kf.Polynomial(2)).fit(X[:4], c2[:, :1]),
        "UniformNoise high": lambda: kf.UniformNoise(0.0, c1),
        "SampledNoise": lambda: kf.SampledNoise(c2),
        "RadialBasis centers": lambda: kf.EDMDc(kf.RadialBasis(np.hstack([c2, c2[:, :1]]))).fit(
            X, U
        ),
        "with_koopman_operator": lambda: m.with_koopman_operator(m.koopman_operator_ * (1 + 1j)),
        "predict": lambda: m.predict(c2, U[:4]),
        "transform": lambda: m.transform(np.hstack([c2, U[:4]])),
        "prediction_error": lambda: sens.prediction_error(c2, U[:4]),
        "step": lambda: est.step(c1, U[0]),
        "step_batch": lambda: est.step_batch(c2, U[:4]),
    }


@pytest.mark.parametrize("name", sorted(_complex_calls()))
def test_regression_complex_inputs_are_refused(name):
    """numpy casts complex to float with only a ComplexWarning, dropping the imaginary part: both
    the Python boundary and the binding refuse complex arrays instead."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", np.exceptions.ComplexWarning)
        with pytest.raises(TypeError, match="must be an array of real numbers"):
            _complex_calls()[name]()


@pytest.mark.parametrize(
    "value",
    [
        np.array([["1", "2"]] * 4),  # parsed as numbers by numpy
        np.array(["2020-01-01"] * 8, dtype="datetime64[D]").reshape(4, 2),  # day counts
        np.ones((4, 2), dtype="timedelta64[s]"),
        [[1.0, 2.0], [3.0]],  # ragged: numpy's ValueError named nothing
        {"a": 1},
        object(),
    ],
    ids=["numeric-strings", "dates", "timedeltas", "ragged", "dict", "object"],
)
@pytest.mark.parametrize("where", ["fit X", "fit U", "UniformNoise", "predict", "step"])
def test_regression_wrong_types_are_named_type_errors(where, value):
    X, U, m, sens, est = fixture_problem()
    call, name = {
        "fit X": (lambda: kf.EDMDc(kf.Polynomial(2)).fit(value, U[:4]), "X"),
        "fit U": (lambda: kf.EDMDc(kf.Polynomial(2)).fit(X[:4], value), "U"),
        "UniformNoise": (lambda: kf.UniformNoise(value, 1.0), "low"),
        "predict": (lambda: m.predict(value, U[:4]), "x"),
        "step": (lambda: est.step(value, U[0]), "x"),
    }[where]
    with pytest.raises(TypeError, match=rf"^{name} must be an array of real numbers"):
        call()


def test_regression_unaligned_arrays_are_copied():
    """An unaligned float64 array was read by the binding through a misaligned pointer (undefined
    behaviour in Rust); it is now copied to an aligned array first."""
    X, U, m, sens, est = fixture_problem()
    x = _unaligned(X[:5])
    assert not x.flags.aligned
    assert_same(m.predict(x, U[:5]), m.predict(X[:5], U[:5]), "predict")
    assert_same(est.step(x[0], U[0]), est.step(X[0], U[0]), "step")


@pytest.mark.parametrize("rcond,alpha", [(2**70, None), (10**400, None), (1e-12, 10**400)])
def test_regression_huge_integer_regularization(rcond, alpha):
    """``np.isfinite(2**70)`` is a numpy TypeError naming nothing."""
    X, U, *_ = fixture_problem()
    with pytest.raises(kf.KoopfastError, match="alpha" if alpha else "rcond"):
        kf.EDMDc(kf.Polynomial(2), rcond=rcond, alpha=alpha).fit(X, U)


def test_regression_integer_alpha_beyond_int64_is_fine():
    X, U, *_ = fixture_problem()
    m = kf.EDMDc(kf.Polynomial(2), alpha=2**70).fit(X, U)
    assert np.all(np.isfinite(m.koopman_operator_))


@pytest.mark.parametrize(
    "kw,name",
    [
        ({"kind": None}, "kind"),
        ({"kind": 3}, "kind"),
        ({"epsilon": None}, "epsilon"),
        ({"epsilon": 1j}, "epsilon"),
        ({"epsilon": [0.1]}, "epsilon"),
    ],
)
def test_regression_radial_basis_option_types(kw, name):
    X, U, *_ = fixture_problem()
    with pytest.raises(TypeError, match=rf"^{name} must be"):
        kf.EDMDc(kf.RadialBasis(np.zeros((2, 3)), **{"kind": "gaussian", **kw})).fit(X, U)


@pytest.mark.parametrize("value", [None, 3, b"direct", ["direct"]])
def test_regression_string_options_types(value):
    *_, sens, _ = fixture_problem()
    with pytest.raises(TypeError, match="^method must be"):
        sens.error_matrix(value)
    with pytest.raises(TypeError, match="^method must be"):
        sens.prediction_error(np.zeros(2), np.zeros(1), method=value)
    with pytest.raises(TypeError, match="^outputs must be"):
        sens.online(value)


def test_regression_eigen_tensors_names_max_q():
    *_, sens, _ = fixture_problem()
    with pytest.raises(kf.KoopfastError, match="max_q = 1"):
        sens.eigen_tensors(max_q=1)


@pytest.mark.parametrize(
    "nx,nu,exc,name",
    [
        (2**64, 1, kf.KoopfastError, "nx"),
        (-1, 1, kf.KoopfastError, "nx"),
        (2, -1, kf.KoopfastError, "nu"),
        (2, np.int64(-1), kf.KoopfastError, "nu"),
        (1e9, 1, TypeError, "nx"),  # was silently int(1e9)
        (float("nan"), 1, TypeError, "nx"),
        (None, 1, TypeError, "nx"),
    ],
)
def test_regression_gram_accumulator_counts(nx, nu, exc, name):
    with pytest.raises(exc, match=rf"^{name} must be"):
        kf.GramAccumulator(kf.EDMDc(), nx, nu)


def test_regression_paper_uniform_overflow_names_c_and_scale():
    with pytest.raises(kf.NonFiniteError, match=r"c \* scale"):
        kf.paper_uniform(1e308, [1.0, 2.0])


def test_regression_add_noise():
    X = np.zeros((4, 2))
    X[1, 1] = np.nan
    with pytest.raises(kf.NonFiniteError, match="^X has NaN"):
        kf.add_noise(X, kf.UniformNoise(0, 1), rng=0)
    with pytest.raises(kf.NonFiniteError, match=r"^X\[0\] plus the noise overflows"):
        kf.add_noise([np.full((3, 1), 1.75e308)], kf.UniformNoise(1e307, 1e307), rng=0)
    with pytest.raises(kf.KoopfastError, match="^rng must be a seed >= 0"):
        kf.add_noise(np.zeros((4, 2)), kf.UniformNoise(0, 1), rng=-1)


def test_regression_ragged_inputs_list():
    X, U, *_ = fixture_problem()
    with pytest.raises(TypeError, match="^U must be an array of real numbers"):
        kf.EDMDc(kf.Polynomial(2)).fit(X[:2], [[1.0, 2.0], [3.0]])


def _far_point_problem():
    X = np.array([[-0.46042657], [-0.1942096], [-0.09155573]])
    m = kf.EDMDc(kf.Polynomial(1)).fit(X)
    sens = kf.NoiseSensitivity(
        m, kf.UniformNoise(0.0, 1e-12), "first_order", n_samples=1, random_state=0
    )
    return m, sens, np.array([[0.99], [2.56e199]])


def test_regression_prediction_std_at_a_far_point_is_finite():
    """The band's std at a far (finite) point overflowed (the members' squares exceed the float
    range although their root mean square does not)."""
    m, sens, x = _far_point_problem()
    member = sens.ensemble_[0, :, 0]
    expected = np.abs(m.transform(x[1]) @ member)  # one member: the std is |Psi D_1|
    np.testing.assert_allclose(sens.prediction_std(x[1]), [expected], rtol=1e-12)
    _, _, std = sens.online().step(x[1], np.zeros(0))
    np.testing.assert_allclose(std, [expected], rtol=1e-12)


def _subnormal_gap_problem():
    X = _hex(["-0x1.81d4fa0f17c0ap-500", "-0x1.457d99b049e39p-501", "-0x1.32e3f1ce8808fp-502"])
    m = kf.EDMDc(kf.Trigonometric(angles=[0], multipliers=[0])).fit(X)
    sens = kf.NoiseSensitivity(
        m, kf.UniformNoise(0.0, 0.0), "first_order", n_samples=0, gap_tol=0.0
    )
    return m, sens


def test_regression_modal_error_matrix_nan_is_an_error():
    """Two distinct subnormal eigenvalues (gap 5e-324 > gap_tol = 0): the modal error matrix was
    NaN (``0 / (lambda_q - lambda_j)`` overflowing) without an error."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankWarning)
        m, sens = _subnormal_gap_problem()
    assert not np.any(sens.delta_koopman_)
    assert not np.any(sens.error_matrix("direct"))
    with pytest.raises(kf.NumericalError, match="gap_tol"):
        sens.error_matrix("modal")


@pytest.mark.xfail(
    strict=True,
    reason="core: the modal formulas divide by eigenvalue gaps above gap_tol without checking "
    "that 1 / gap is finite (NoiseSensitivity::error_matrix / EigenSensitivity)",
)
def test_regression_modal_error_matrix_of_a_zero_shift_is_zero():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankWarning)
        m, sens = _subnormal_gap_problem()
    np.testing.assert_array_equal(sens.error_matrix("modal"), 0.0)


_HUGE_X = ["-0x1.0d722eac58934p+331", "-0x1.c69cfda5f6094p+329", "-0x1.aca26108dcc3fp+328"]


@pytest.mark.parametrize("estimator", ["second_order", "first_order"])
def test_regression_ensemble_nan_is_an_error(estimator):
    """Data of magnitude 4.6e99 and a rank-deficient G: the expansions' ensemble members were NaN
    (for zero noise too) without an error. (The deconvolved band is a jackknife, not this
    ensemble; the sensitivity suite checks it is finite or an error.)"""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = kf.EDMDc(kf.Trigonometric(angles=[0], multipliers=[0])).fit(_hex(_HUGE_X))
        with pytest.raises(kf.NonFiniteError, match="ensemble"):
            kf.NoiseSensitivity(m, kf.UniformNoise(0.0, 0.0), estimator, n_samples=1)


@pytest.mark.xfail(
    strict=True,
    reason="core: noise_ensemble (rust/core/src/sensitivity.rs) forms inf * 0 at features of "
    "magnitude ~1e99 with a null-space projector; zero noise should give zero members",
)
def test_regression_ensemble_of_zero_noise_is_zero():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = kf.EDMDc(kf.Trigonometric(angles=[0], multipliers=[0])).fit(_hex(_HUGE_X))
        s = kf.NoiseSensitivity(m, kf.UniformNoise(0.0, 0.0), "first_order", n_samples=1)
    np.testing.assert_array_equal(s.ensemble_, 0.0)


def test_regression_uniform_mean_near_the_float_maximum():
    """The uniform mean was (low + high) / 2, which overflows near the float maximum."""
    np.testing.assert_array_equal(kf.UniformNoise(1e308, 1e308).mean, [1e308])
