"""Model kernels of the predictive filter and the condensed constraint Jacobian (O(N) model work).

Kernels (one RK4 sample step, the model right-hand side and its 22 x 23 Jacobian, the constraint
signals and their state Jacobian) are small SX Functions. With `compile=True` each is compiled to
C and cached on disk (perfusion_model.compiled, only on a cache miss); a kernel that
cannot be compiled, or whose compiled output differs from the CasADi virtual machine's at a test
point, is used uncompiled (same numbers, slower); `KernelSet.compiled` says which.

Condensing (`condensed_jacobian`, used by `PredictiveFilter` for shooting = "condensed"): the
sensitivity S_i = d x_i / d(u_0..u_{i-1}) (nx x i) is carried through each RK4 step as a forward
sensitivity along the directions [S_i 0; 0 1] (`step_sensitivity`),
    dk1 = J(x, u) V,  dk_s = J(x_s, u) [V_x + c h dk_{s-1}; V_u],  S_{i+1} = V_x + h/6 (dk1 + 2 dk2 +
    2 dk3 + dk4),
and the constraint rows are C(x_i) S_i: 4N right-hand-side Jacobians per evaluation instead of the
O(N^2) forward sweeps that single shooting's AD needs, and 22 x 23 x i products instead of forming
the 22 x 23 step Jacobian (22 x 23 x 23 per stage), which at N = 3 cost more than the jrhs calls.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys

import casadi as ca
import numpy as np

from perfusion_model.compiled import compile_functions


@contextlib.contextmanager
def c_stdout_silenced():
    """File descriptor 1 to /dev/null while a solver is built: qpOASES writes its licence banner from C++
    at construction (twice per filter, into every node log and console) even with printLevel none."""
    sys.stdout.flush()
    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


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

    def step_sensitivity(self, x, u, V, *m):
        """d x+ along the directions V ((nx + 1) x k: rows x then u) of one sample step, MX.

        Forward sensitivity through the RK4 stages, dk_s = J(x_s, u) [dx_s; du]: the products are
        22 x 23 x k with k = the directions (the inputs so far), not the 22 x 23 x 23 of the full
        step Jacobian (k <= N: at N = 3 the stage costs little more than its four jrhs calls)."""
        nx, h = self.nx, self.h
        dx, du = V[:nx, :], V[nx:, :]
        for _ in range(self.substeps):
            k1 = self.rhs(x, u, *m)
            d1 = ca.mtimes(self.jrhs(x, u, *m), ca.vertcat(dx, du))
            x2 = x + h / 2 * k1
            k2 = self.rhs(x2, u, *m)
            d2 = ca.mtimes(self.jrhs(x2, u, *m), ca.vertcat(dx + h / 2 * d1, du))
            x3 = x + h / 2 * k2
            k3 = self.rhs(x3, u, *m)
            d3 = ca.mtimes(self.jrhs(x3, u, *m), ca.vertcat(dx + h / 2 * d2, du))
            x4 = x + h * k3
            d4 = ca.mtimes(self.jrhs(x4, u, *m), ca.vertcat(dx + h * d3, du))
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + self.rhs(x4, u, *m))
            dx = dx + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
        return dx


def condensed_jacobian(ks: KernelSet, x0, U, nc: int, *m):
    """(states x_1..x_N as MX list, dg/dU as MX (N*nc x N), rows ordered [g_1; g_2; ...]).

    S_i = d x_i / d(u_0..u_{i-1}) (nx x i) is carried forward: S_{i+1} = sensitivity of the step
    along [S_i 0; 0..0 1]."""
    N = U.numel()
    xs, rows = [], []
    x, S = x0, ca.MX(ks.nx, 0)
    for i in range(N):
        V = ca.vertcat(ca.horzcat(S, ca.MX(ks.nx, 1)), ca.DM(np.eye(1, i + 1, i)))
        S = ks.step_sensitivity(x, U[i], V, *m)
        x = ks.step(x, U[i], *m)
        xs.append(x)
        rows.append(ca.horzcat(ca.mtimes(ks.jsig(x), S), ca.MX(nc, N - i - 1)))
    return xs, ca.vertcat(*rows)
