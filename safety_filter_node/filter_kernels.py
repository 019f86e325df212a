"""Model kernels of the predictive filter and the condensed constraint Jacobian (O(N) model work).

Kernels (one RK4 sample step, the model right-hand side and its 22 x 23 Jacobian, the constraint
signals and their state Jacobian) are small SX Functions. With `compile=True` each is turned into
C by CasADi's code generator, compiled once with the system C compiler (`cc -O1`, ~15 s for all of
them) and loaded with `casadi.external`; the shared library is cached on disk under a name that
is the SHA-256 of the Function's serialized graph, the flags and CasADi's version, so the key
changes whenever the model, the configuration baked into a kernel (sample time, substeps,
constraints) or CasADi (its code generator) changes; the C is generated only on a miss. The cache directory is $GLYCO_GUARD_KERNEL_CACHE, else
~/.cache/glyco_guard/filter_kernels (a temporary directory if that is not writable). A kernel that
cannot be compiled, or whose compiled output differs from the CasADi virtual machine's at a test
point, is used uncompiled (same numbers, ~6x slower); `KernelSet.compiled` says which.

Condensing (`step_jacobian`, used by `PredictiveFilter` for shooting = "condensed"): the Jacobian of
one RK4 step follows from the right-hand-side Jacobians at the four stage points by the chain rule
    dk1 = J(x, u) [I 0; 0 1],  dk_s = J(x_s, u) [I + c h dk_{s-1}; 0 1],  dx+ = [I 0] + h/6 (dk1 +
    2 dk2 + 2 dk3 + dk4),
dense 22 x 23 products; the sensitivity of x_i to u_j (j < i) is S_i = A_{i-1} S_{i-1} + B_{i-1} e^T,
and the constraint rows are C(x_i) S_i. That is 4N right-hand-side Jacobians per evaluation instead
of the O(N^2) forward sweeps that single shooting's AD needs.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings

import casadi as ca
import numpy as np

JIT_FLAGS = ("-O1",)


def cache_dir() -> str:
    d = os.environ.get("GLYCO_GUARD_KERNEL_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "glyco_guard", "filter_kernels")
    try:
        os.makedirs(d, exist_ok=True)
        if os.access(d, os.W_OK):
            return d
    except OSError:
        pass
    d = os.path.join(tempfile.gettempdir(), "glyco_guard_filter_kernels")
    os.makedirs(d, exist_ok=True)
    return d


def _source(fn: ca.Function, reverse: bool) -> str:
    cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    cg.add(fn)
    if reverse:
        cg.add(fn.reverse(1))
    return cg.dump()


def _key(fn: ca.Function, reverse: bool) -> str:
    """The library's name: a hash of the Function's serialized graph (what determines the C; ~6x
    cheaper than generating the C just to name it), the derivative wanted, the flags and CasADi's
    version (its code generator)."""
    blob = fn.serialize() + f"\0{reverse}\0{' '.join(JIT_FLAGS)}\0{ca.__version__}"
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def compile_functions(jobs: list) -> list:
    """jobs: (fn, test_args, reverse). Returns [(Function, compiled?)] in the same order.

    Missing libraries are compiled in parallel (one `cc` process each). reverse: also compile the
    first-order reverse derivative (`adj1_<name>`, which casadi.external picks up), so the external
    can sit in an NLP graph that CasADi differentiates once per solve for the multipliers. A kernel
    that fails (no compiler, unwritable cache, output differs from the VM's) is returned as is."""
    d = cache_dir()
    plans = []
    for fn, args, reverse in jobs:
        try:
            lib = os.path.join(d, f"{fn.name()}_{_key(fn, reverse)}.so")
            proc = tmp = None
            if not os.path.exists(lib):
                src = _source(fn, reverse)
                tmp = tempfile.mkdtemp(dir=d)
                c_file = os.path.join(tmp, f"{fn.name()}.c")
                with open(c_file, "w") as fh:
                    fh.write(src)
                proc = subprocess.Popen(["cc", *JIT_FLAGS, "-fPIC", "-shared", "-o",
                                         os.path.join(tmp, "lib.so"), c_file, "-lm"],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            plans.append((lib, proc, tmp, None))
        except Exception as exc:
            plans.append((None, None, None, exc))
    out = []
    for (fn, args, _), (lib, proc, tmp, err) in zip(jobs, plans):
        try:
            if err is not None:
                raise err
            if proc is not None:
                _, stderr = proc.communicate(timeout=900)
                if proc.returncode:
                    raise RuntimeError(f"cc failed: {stderr.decode(errors='replace')[-300:]}")
                os.replace(os.path.join(tmp, "lib.so"), lib)   # atomic for concurrent builders
            ext = ca.external(fn.name(), lib)
            for r, g in zip(fn.call(args), ext.call(args)):
                r, g = np.array(r), np.array(g)
                if r.shape != g.shape or not np.allclose(r, g, rtol=1e-12, atol=1e-14):
                    raise RuntimeError("compiled output differs from the CasADi VM")
            out.append((ext, True))
        except Exception as exc:
            warnings.warn(f"predictive filter: kernel {fn.name()} not compiled ({exc}); using the "
                          "CasADi VM", RuntimeWarning, stacklevel=2)
            out.append((fn, False))
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
    return out


class KernelSet:
    """step(x, u[, m]) -> x+, rhs(x, u[, m]), jrhs(x, u[, m]) (nx x nx+1), sig(x) -> (g, s),
    jsig(x) (nc x nx)."""

    def __init__(self, model, sig_fn: ca.Function, nx: int, dt: float, substeps: int,
                 compile: bool, x_test, with_mismatch: bool = False):
        """with_mismatch: step, rhs and jrhs take a third input m (nx), the multiplicative mismatch of
        every state's reaction term (the plant's `m`); without it m = 1 is baked in (the paper)."""
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u")
        m = ca.SX.sym("m", nx) if with_mismatch else ca.DM.ones(nx)
        extra = [m] if with_mismatch else []
        self.with_mismatch = with_mismatch
        self.nx, self.h, self.substeps = nx, dt / substeps, substeps
        k = model.rhs_fn(x, u, m)
        step = model.rk4_function(substeps, "pf_step_rk4")(x, u, m, dt)
        g, s = sig_fn(x)
        tag = "_m" if with_mismatch else ""
        fns = {
            "step": ca.Function(f"pf_step{tag}", [x, u] + extra, [step]),
            "rhs": ca.Function(f"pf_rhs{tag}", [x, u] + extra, [k]),
            "jrhs": ca.Function(f"pf_jrhs{tag}", [x, u] + extra,
                                [ca.densify(ca.jacobian(k, ca.vertcat(x, u)))]),
            "sig": ca.Function("pf_sig", [x], [g, s]),
            "jsig": ca.Function("pf_jsig", [x], [ca.densify(ca.jacobian(g, x))]),
        }
        xt = np.asarray(x_test, dtype=float)
        test_args = {1: [xt], 2: [xt, 0.5], 3: [xt, 0.5, np.full(nx, 1.1)]}
        if compile:
            done = compile_functions([(fn, test_args[fn.n_in()], key in ("step", "sig"))
                                      for key, fn in fns.items()])
        else:
            done = [(fn, False) for fn in fns.values()]
        self.compiled = {}
        for key, (fn, ok) in zip(fns, done):
            setattr(self, key, fn)
            self.compiled[key] = ok

    def step_jacobian(self, x, u, *m):
        """(A, B) of the sample step at (x, u) (and m if with_mismatch), MX, chain rule over RK4."""
        nx, h = self.nx, self.h
        E = ca.DM(np.eye(nx, nx + 1))               # d x / d(x, u)
        eu = ca.DM(np.eye(1, nx + 1, nx))           # d u / d(x, u)
        dx = E
        for _ in range(self.substeps):
            k1 = self.rhs(x, u, *m)
            d1 = ca.mtimes(self.jrhs(x, u, *m), ca.vertcat(dx, eu))
            x2 = x + h / 2 * k1
            k2 = self.rhs(x2, u, *m)
            d2 = ca.mtimes(self.jrhs(x2, u, *m), ca.vertcat(dx + h / 2 * d1, eu))
            x3 = x + h / 2 * k2
            k3 = self.rhs(x3, u, *m)
            d3 = ca.mtimes(self.jrhs(x3, u, *m), ca.vertcat(dx + h / 2 * d2, eu))
            x4 = x + h * k3
            k4 = self.rhs(x4, u, *m)
            d4 = ca.mtimes(self.jrhs(x4, u, *m), ca.vertcat(dx + h * d3, eu))
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            dx = dx + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
        return dx[:, :nx], dx[:, nx]


def condensed_jacobian(ks: KernelSet, x0, U, nc: int, *m):
    """(states x_1..x_N as MX list, dg/dU as MX (N*nc x N), rows ordered [g_1; g_2; ...])."""
    N = U.numel()
    S = ca.MX(ks.nx, N)
    xs, rows = [], []
    x = x0
    for i in range(N):
        A, B = ks.step_jacobian(x, U[i], *m)
        S = ca.mtimes(A, S) if i else S
        S = S + ca.mtimes(B, ca.DM(np.eye(1, N, i)))
        x = ks.step(x, U[i], *m)
        xs.append(x)
        rows.append(ca.mtimes(ks.jsig(x), S))
    return xs, ca.vertcat(*rows)
