"""Predictive filter core (paper §"Predictive filter"): the minimal certified modification of u_d.
(Its settings and its audit record: filter_config.py.)

Problem solved every sample (x_k measured, u_d desired, θ the margins):

    min_{u, ε}  (u_d - u_0)² + w Σ ε            (w = slack_weight = 1e8, the paper's V_p)
    s.t.  x_0 = x_k,  x_{i+1} = f(x_i, u_i)       (nominal plant, m = 1, RK4 over Ts = 5 min)
          0 <= u_i <= 1                          (hard, never relaxed)
          g_j(x_i) + θ_{t(j)} <= ε_{ij},  ε >= 0  (soft, one row per configured constraint j)

Choices (measured, see docs/filter_solver_choice.md):
- The i = 0 constraint is a function of the measured x_k only, so no input can change it; its
  slack would add a constant to the cost. It is evaluated and reported (`g_now`) but not imposed.
  u_N only affects x_{N+1}, which carries no constraint, so it is not a decision variable: the
  plan is u_0..u_{N-1} and the constraints act on x_1..x_N.
- Single shooting with the states eliminated (N inputs + N·n_c slacks), solved by CasADi's
  sqpmethod with qrqp (CasADi's own active-set QP) and a constant Hessian (the objective's, plus a
  proximal term on the rest). Not qpOASES, the earlier default (`solver: sqp_qpoases` keeps it):
  CasADi hot-starts each of its QPs from the previous QP's working set, and after one failed
  homotopy the following samples kept failing (bench/filter_qp_solver.py: 63 fallbacks in 1200
  samples with the one-step estimate, 0 with qrqp or a fresh qpOASES instance). The exact
  Lagrangian Hessian would carry w·∇²g (multipliers up to 1e8 when slacks are active); leaving it
  out keeps every QP convex and well scaled, while the SQP fixed point is still the KKT point of
  the true problem. Built once; each call is one nlpsol evaluation, warm-started
  from the shifted last certified plan with u_0 = u_d, and (qrqp) from multipliers that encode the
  active set the witness check predicted for that plan (from zero multipliers qrqp adds one bound
  per iteration, one sparse QR each: ~N iterations per QP).
- shooting = "condensed" (default): the same NLP and solver, but sqpmethod gets its constraint
  Jacobian from `filter_kernels.condensed_jacobian` (`jac_fg` option): the sensitivity of x_i to
  u_0..u_{i-1} carried forward through each RK4 step (four right-hand-side Jacobians per stage),
  rows C(x_i)·S_i, O(N) model evaluations instead of single shooting's O(N²) forward AD.
  The model kernels (step, rhs, its Jacobian, the signals) are compiled once with the system C
  compiler and cached on disk (`compile_kernels`, once per machine, then loaded; without a compiler the
  CasADi VM runs them, same numbers to 1e-12, slower). The witness check and the re-check run the
  same compiled step. "single" (SX expanded, CasADi AD) and "multiple" are kept for comparison;
  with solver "ipopt", "condensed" builds the single-shooting NLP.
- Every solver answer is re-checked by an independent forward simulation of the plan (`predict`):
  the recorded predictions and slacks are the model's, not the solver's. If the solver's u_0 is
  within `snap_tol` of u_d and the plan starting with u_d has no more slack, u_d itself is applied.

Failure policy (each line is tested in test/test_safety_filter_policy.py):
1. u_d is never applied uncertified: it is applied only as u_0 of a plan certified this sample.
2. The hard bounds are never relaxed and the output is always finite, in [0, 1].
3. Solver failure, non-finite result, or a wall-clock overrun of `deadline_ms` (measured around
   the whole call; the solver's own limits act only per iteration, so the clock is checked here
   after the solve and a late answer is discarded): apply the next element of the last certified
   plan (a plan is applied for N samples in total: u_0 when certified, u_1..u_{N-1} on the next
   failures); after that `fallback_input` (default 1.0, all low-glucose medium, which lowers
   q_glc). The record names the fallback and the reason.
4. No sticky failure: the solver keeps no state between calls (qrqp starts every QP from the given
   point only), and the next sample solves afresh.
5. Invalid inputs (non-finite x_k or u_d, u_d outside [0, 1], θ non-finite or outside
   [theta_min, theta_max], wrong shapes) are flagged in `input_flags` and take the same fallback;
   `filter` never raises for them. `set_theta` and the config reject a bad θ with ValueError.
"""
from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from perfusion_model.glycosylation import glycosylation_map
from perfusion_model.reactor import MINUTES_PER_DAY, N_STATES, STATE_NAMES, ReactorModel
from safety_filter_node.filter_config import SOLVERS, FilterConfig, FilterRecord
from safety_filter_node.filter_inputs import as_array, as_scalar, check_theta
from safety_filter_node.filter_kernels import KernelSet, c_stdout_silenced, condensed_jacobian


ZERO_STEP = "Search_Direction_Becomes_Too_Small"


def _converged(stats: dict) -> bool:
    """The SQP's answer is a KKT point: converged, or stopped because the QP step became zero (the
    iterate then solves its own linearisation; only the multipliers miss tol_du, their residual
    growing with the 1e8 slack weight; qrqp, 2 of 6000 `paper` samples, both slack-active at u = 1).
    Either way the plan is then checked by the independent forward simulation, like every answer."""
    return bool(stats.get("success", False)) or stats.get("return_status") == ZERO_STEP


class PredictiveFilter:
    """Build once per (model, config); then `filter(x, u_d, theta)` every sample."""

    def __init__(self, model: ReactorModel, config: FilterConfig | None = None):
        self.model = model
        self.config = cfg = config or FilterConfig()
        self.N = cfg.horizon
        self.nc = len(cfg.constraints)
        self._theta = np.full(cfg.n_theta, cfg.theta_default)
        self._step = model.rk4_function(cfg.substeps, "filter_rk4")
        self._dt = cfg.sample_minutes / MINUTES_PER_DAY
        self._with_m = cfg.disturbance_estimate != "none"
        self._step_pair = None
        self._build_signals()
        x_test = model.feed_vector(0.5) + 1.0
        self.kernels = KernelSet(model, self._g, N_STATES, self._dt, cfg.substeps,
                                 cfg.compile_kernels, x_test, with_mismatch=self._with_m)
        self._build_predict()
        self._build_solver()
        self._fault_fail = False
        self._fault_delay_ms = 0.0
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build_signals(self):
        """g(x) (n_c): signal - upper, or lower - signal, so that g <= 0 is the constraint."""
        x = ca.SX.sym("x", N_STATES)
        q = self.model.rates_fn(x, ca.DM.ones(N_STATES))[0]
        g0_map = glycosylation_map(self.config.glycosylation)
        rows, sig_rows = [], []
        for c in self.config.constraints:
            if c.signal == "q_glc":
                s = q
            elif c.signal == "p_g0":
                s = g0_map(q)
            else:
                s = x[STATE_NAMES.index(c.signal[6:])]
            sig_rows.append(s)
            rows.append(s - c.bound if c.sense == "upper" else c.bound - s)
        self._g = ca.Function("g", [x], [ca.vertcat(*rows), ca.vertcat(*sig_rows)])
        self._theta_map = np.array([c.theta_index for c in self.config.constraints])

    def _step_x(self, x, u, m=None):
        return self._step(x, u, ca.DM.ones(N_STATES) if m is None else m, self._dt)

    def _build_predict(self):
        """predict(x_k, U) -> (g over i = 0..N as n_c x (N+1), signals n_c x (N+1)).

        Chains the (compiled) step and signal kernels; the witness check maps it over 3 plans and
        the re-check over 2 (the solver's plan and the same plan with u_0 = u_d) in one call."""
        ks = self.kernels
        x0 = ca.MX.sym("x0", N_STATES)
        U = ca.MX.sym("U", self.N)
        ms = [ca.MX.sym("m", N_STATES)] if self._with_m else []
        x, gs, ss = x0, [], []
        g, s = ks.sig(x)
        gs.append(g), ss.append(s)
        for i in range(self.N):
            x = ks.step(x, U[i], *ms)
            g, s = ks.sig(x)
            gs.append(g), ss.append(s)
        self._predict = ca.Function("predict", [x0, U] + ms, [ca.horzcat(*gs), ca.horzcat(*ss)])
        self._predict_many = self._predict.map(3)
        self._predict_two = self._predict.map(2)

    def _build_solver(self):
        cfg, N, nc = self.config, self.N, self.nc
        U = ca.MX.sym("U", N)
        E = ca.MX.sym("E", nc * N)
        x0 = ca.MX.sym("x0", N_STATES)
        ud = ca.MX.sym("ud")
        th = ca.MX.sym("theta", cfg.n_theta)
        ms = [ca.MX.sym("m", N_STATES)] if self._with_m else []
        mm = ms[0] if ms else None
        th_rows = th[self._theta_map.tolist()] if nc > 1 or cfg.n_theta > 1 else th
        cons, lbg, ubg, w = [], [], [], [U, E]
        self._condensed = cfg.shooting == "condensed" and SOLVERS[cfg.solver][0] == "sqpmethod"
        self._warm_lam = SOLVERS[cfg.solver] == ("sqpmethod", "qrqp") and cfg.shooting != "multiple"
        if self._condensed:
            xs, JU = condensed_jacobian(self.kernels, x0, U, nc, *ms)
            for i in range(N):
                cons.append(self.kernels.sig(xs[i])[0] + th_rows - E[i * nc:(i + 1) * nc])
            lbg, ubg = [-ca.inf] * (N * nc), [0.0] * (N * nc)
        elif cfg.shooting in ("single", "condensed"):    # condensed with IPOPT: single shooting
            x = x0
            for i in range(N):
                x = self._step_x(x, U[i], mm)
                cons.append(self._g(x)[0] + th_rows - E[i * nc:(i + 1) * nc])
                lbg += [-ca.inf] * nc
                ubg += [0.0] * nc
        else:
            X = ca.MX.sym("X", N_STATES * N)
            w.append(X)
            x = x0
            for i in range(N):
                xi = X[i * N_STATES:(i + 1) * N_STATES]
                cons.append(self._step_x(x, U[i], mm) - xi)
                lbg += [0.0] * N_STATES
                ubg += [0.0] * N_STATES
                cons.append(self._g(xi)[0] + th_rows - E[i * nc:(i + 1) * nc])
                lbg += [-ca.inf] * nc
                ubg += [0.0] * nc
                x = xi
        wv = ca.vertcat(*w)
        self._nw = wv.numel()
        f = (ud - U[0]) ** 2 + cfg.slack_weight * ca.sum1(E)
        p = ca.vertcat(x0, ud, th, *ms)
        nlp = {"x": wv, "p": p, "f": f, "g": ca.vertcat(*cons)}
        self._jac_fg = None
        if self._condensed:
            grad = ca.vertcat(-2 * (ud - U[0]), ca.DM.zeros(N - 1), ca.DM.ones(nc * N) * cfg.slack_weight)
            jac = ca.horzcat(JU, -ca.DM.eye(nc * N))
            self._jac_fg = ca.Function("pf_jac_fg", [wv, p], [f, grad, nlp["g"], jac], ["x", "p"],
                                       ["f", "grad:f:x", "g", "jac:g:x"])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._lbx = np.concatenate([np.zeros(N + nc * N), -np.inf * np.ones(self._nw - N - nc * N)])
        self._ubx = np.concatenate([np.ones(N), np.inf * np.ones(self._nw - N)])
        with c_stdout_silenced():      # qpOASES prints its licence banner whatever printLevel says
            self.solver = self._make_nlpsol(nlp, wv, p)
            # the guess's attempt is cut short where qrqp would iterate long (up to its 1000): it
            # is redone from zero multipliers anyway
            self._solver_guess = self._make_nlpsol(nlp, wv, p, 2 * (self._nw + N * nc)) if self._warm_lam else None

    def _make_nlpsol(self, nlp, wv, p, qp_max_iter=None):
        """Constant Hessian (objective + `proximal`) for the SQP variants, exact for IPOPT."""
        cfg = self.config
        plugin, qp = SOLVERS[cfg.solver]
        if plugin == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                    "ipopt.max_iter": cfg.max_iter, "ipopt.tol": 1e-10,
                    "ipopt.max_wall_time": cfg.deadline_ms / 1e3,
                    "ipopt.warm_start_init_point": "yes", "expand": True}
            return ca.nlpsol("pf", "ipopt", nlp, opts)
        diag = np.full(self._nw, cfg.proximal)
        diag[0] = 2.0
        sigma = ca.MX.sym("sigma")
        lam_g = ca.MX.sym("lam_g", nlp["g"].numel())
        hess = ca.Function("hess_lag", [wv, p, sigma, lam_g],
                           [sigma * ca.DM(ca.Sparsity.diag(self._nw), diag)],
                           ["x", "p", "lam:f", "lam:g"], ["triu:hess:gamma:x:x"])
        qp_opts = {"qpoases": {"printLevel": "none", "sparse": cfg.shooting == "multiple",
                               "error_on_fail": False},
                   "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10,
                                     "max_iter": 20000, "polish": True}, "error_on_fail": False,
                            "warm_start_primal": True},
                   "daqp": {"error_on_fail": False},
                   "qrqp": {"print_iter": False, "print_header": False, "print_info": False,
                            "error_on_fail": False}}[qp]
        if qp_max_iter is not None:
            qp_opts = dict(qp_opts, max_iter=qp_max_iter)
        opts = {"qpsol": qp, "qpsol_options": qp_opts, "hess_lag": hess, "max_iter": cfg.max_iter,
                "print_header": False, "print_iteration": False, "print_status": False,
                "print_time": False, "tol_pr": 1e-10, "tol_du": cfg.tol_du, "error_on_fail": False,
                "min_step_size": 1e-14, "expand": True, "jit": cfg.jit,
                "jit_options": {"flags": ["-O2"], "verbose": False}}
        if self._jac_fg is not None:            # condensed: our O(N) Jacobian, compiled kernels
            opts.update(jac_fg=self._jac_fg, expand=False, jit=False, calc_lam_p=False)
        return ca.nlpsol("pf", "sqpmethod", nlp, opts)

    # ------------------------------------------------------------------ public API
    def reset(self):
        """Forget the last certified plan and the sample counter."""
        self._plan = None
        self._plan_age = 0
        self._k = 0
        self._last_xu = None          # (x, u_applied) of the last call, for the one-step estimate
        self._m_est = None
        self._m_now = None
        self._estimate_ms = 0.0

    def set_theta(self, theta) -> None:
        """Store the margins used when `filter` gets theta=None; raises ValueError if out of range."""
        t = check_theta(theta, self.config)
        if isinstance(t, str):
            raise ValueError(f"theta: {t}")
        self._theta = t

    def theta_error(self, theta) -> str | None:
        """Why `theta` would be rejected by set_theta (None if it is acceptable); no side effects."""
        t = check_theta(theta, self.config)
        return f"theta: {t}" if isinstance(t, str) else None

    @property
    def theta(self) -> np.ndarray:
        return self._theta.copy()

    def inject_fault(self, fail: bool = False, delay_ms: float = 0.0) -> None:
        """Test hook: make the next call's solve fail, or take delay_ms longer (inside the clock)."""
        self._fault_fail = bool(fail)
        self._fault_delay_ms = float(delay_ms)

    def mismatch_estimate(self, x) -> np.ndarray:
        """One-step estimate of m from x_k and the last call's (x_{k-1}, u_{k-1}), without storing it.

        Per state, the residual r = x_k − f(x_{k-1}, u_{k-1}, 1) divided by that state's reaction
        contribution over the sample, d = f(·, ·, 2) − f(·, ·, 1) (exact when the states' terms do not
        interact within a sample); 1 where |d| is negligible; clipped to [estimate_min, estimate_max]
        and smoothed with the previous estimate."""
        cfg = self.config
        if self._last_xu is None:
            return np.ones(N_STATES) if self._m_est is None else self._m_est.copy()
        xp, up = self._last_xu
        if self._step_pair is None:            # both nominal and doubled-m steps in one call
            self._step_pair = self.kernels.step.map(2)
        ones = np.ones(N_STATES)
        xs = np.array(self._step_pair(np.tile(xp, (2, 1)).T, np.array([[up, up]]),
                                      np.stack([ones, 2 * ones], axis=1)))
        f1 = xs[:, 0]
        d = xs[:, 1] - f1
        r = np.asarray(x, float) - f1
        ok = np.abs(d) > 1e-9 * (1.0 + np.abs(xp))
        m = np.ones(N_STATES)
        m[ok] = 1.0 + r[ok] / d[ok]
        m = np.clip(m, cfg.estimate_min, cfg.estimate_max)
        if self._m_est is not None and cfg.estimate_smoothing > 0:
            m = cfg.estimate_smoothing * self._m_est + (1 - cfg.estimate_smoothing) * m
        return m

    def filter(self, x, u_d, theta=None, mismatch=None) -> FilterRecord:
        """Certify u_d or return its minimal modification; never raises for bad x, u_d or θ.

        mismatch: the m to predict with when disturbance_estimate is "oracle" (ignored otherwise;
        a missing or invalid one is flagged and takes the fallback)."""
        t_start = time.perf_counter()
        self._k += 1
        fail, delay = self._fault_fail, self._fault_delay_ms
        self._fault_fail, self._fault_delay_ms = False, 0.0
        flags = []
        x = as_array(x, N_STATES, "x", flags)
        ud = as_scalar(u_d, flags)
        th = self._theta if theta is None else check_theta(theta, self.config)
        if isinstance(th, str):
            flags.append(f"theta {th}")
            th = self._theta
        self._m_now, self._estimate_ms = None, 0.0
        if self._with_m and not flags:
            t_e = time.perf_counter()
            if self.config.disturbance_estimate == "oracle":
                m = as_array(mismatch if mismatch is not None else np.nan, N_STATES, "mismatch", flags)
            else:
                m = self.mismatch_estimate(x)
                self._m_est = m
            self._m_now = m
            self._estimate_ms = (time.perf_counter() - t_e) * 1e3
        if flags:
            rec = self._fallback(t_start, ud, th, flags, "invalid input", "", 0, 0.0)
            self._remember(x, rec)
            return rec
        t_solve = time.perf_counter()
        if delay:
            time.sleep(delay / 1e3)
        plan, g_all, s_all, status, iters, failure = self._certify(x, ud, th)
        solve_ms = (time.perf_counter() - t_solve) * 1e3
        if fail:
            failure = "injected solver failure"
        if not failure and (time.perf_counter() - t_start) * 1e3 > self.config.deadline_ms:
            failure = f"deadline {self.config.deadline_ms} ms overrun"
        if failure:
            rec = self._fallback(t_start, ud, th, flags, failure, status, iters, solve_ms)
        else:
            self._plan, self._plan_age = plan, 0
            rec = self._record(t_start, ud, plan[0], True, "none", 0, "", flags, th, g_all, s_all, plan,
                               status, iters, solve_ms)
        self._remember(x, rec)
        return rec

    def _remember(self, x, rec) -> None:
        if self.config.disturbance_estimate != "one_step":
            return
        ok = x is not None and np.size(x) == N_STATES and np.all(np.isfinite(x))
        self._last_xu = (np.asarray(x, float).copy(), float(rec.u_applied)) if ok else None

    # ------------------------------------------------------------------ internals
    def _certify(self, x, ud, th):
        """(plan, g + θ, signals, status, iterations, failure): witness check first, else the NLP.

        A plan starting with u_d with no predicted slack makes the cost 0, the global minimum, so
        u_d is certified without a solve. Witnesses: the shifted last plan, u_d held, and u_d
        followed by fallback_input."""
        cfg = self.config
        tail = self._shifted_tail()
        cands = [np.r_[ud, tail if tail is not None else np.full(self.N - 1, ud)],
                 np.full(self.N, ud), np.r_[ud, np.full(self.N - 1, cfg.fallback_input)]]
        mx = self._m_args(3)
        g_c, s_c = (np.array(v) for v in self._predict_many(np.tile(x, (3, 1)).T, np.array(cands).T, *mx))
        for n, cand in enumerate(cands):
            g, s = self._split(g_c, s_c, n, th)
            if np.all(np.isfinite(g)) and np.all(g[:, 1:] <= cfg.feas_tol):
                return cand, g, s, "certified_by_witness", 0, ""
        # warm start from the shifted last certified plan; if that fails, once more from u_d held
        # (a warm start near a bound can stall the SQP where a cold one converges, and since a
        # failure leaves the last plan unchanged, warm-only retries would fail sample after sample)
        # (qrqp) first from the witness's active set: only a clean convergence is kept, anything
        # else (a zero step short of tol_du, a failure) is solved again from zero multipliers
        iters = 0
        tries = [(0, True)] if self._warm_lam else []
        for n, guess in tries + [(0, False), (1, False)]:
            tail = cands[n][1:]
            w0 = np.zeros(self._nw)
            w0[0] = ud
            w0[1:self.N] = tail
            w0[self.N * (1 + self.nc):] = np.tile(x, (self._nw - self.N * (1 + self.nc)) // N_STATES)
            lam = self._lam_guess(g_c, n, th) if guess else {}
            solver = self._solver_guess if guess else self.solver
            sol = solver(x0=w0, p=np.concatenate([x, [ud], th, *self._m_args(0)]),
                         lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg, **lam)
            stats = solver.stats()
            status = str(stats.get("return_status", ""))
            iters += int(stats.get("iter_count", -1))
            if guess:
                if stats.get("success", False):
                    break
                continue
            if _converged(stats) or np.array_equal(tail, cands[1][1:]):
                break
            status = f"cold retry after warm start: {status}"
        w = np.array(sol["x"]).ravel()
        plan = w[:self.N]
        if not _converged(stats):
            return plan, None, None, status, iters, f"solver failed: {status}"
        if not np.all(np.isfinite(w)):
            return plan, None, None, status, iters, "non-finite solver result"
        if np.any(plan < -1e-7) or np.any(plan > 1 + 1e-7):
            return plan, None, None, status, iters, "solver result outside input bounds"
        plan = np.clip(plan, 0.0, 1.0)
        snap = abs(plan[0] - ud) <= cfg.snap_tol    # solver tolerance: re-check u_d itself too
        trial = np.r_[ud, plan[1:]]
        if snap:                                    # both plans in one mapped simulation
            g_c, s_c = (np.array(v) for v in self._predict_two(np.tile(x, (2, 1)).T,
                                                               np.array([plan, trial]).T, *self._m_args(2)))
            (g_all, s_all), (g_t, s_t) = self._split(g_c, s_c, 0, th), self._split(g_c, s_c, 1, th)
        else:
            g_all, s_all = self._eval(x, plan, th)
        if not np.all(np.isfinite(g_all)):
            return plan, None, None, status, iters, "non-finite prediction"
        if snap:
            if (np.all(np.isfinite(g_t)) and np.maximum(0.0, g_t[:, 1:]).sum()
                    <= np.maximum(0.0, g_all[:, 1:]).sum() + cfg.feas_tol):
                plan, g_all, s_all = trial, g_t, s_t
        return plan, g_all, s_all, status, iters, ""

    def _lam_guess(self, g_c, n, th):
        """Multipliers that start qrqp's first QP from the active set the witness predicted for the
        guess's plan: a row with predicted slack active (λ_g = w, its slack free), every other row
        inactive (its slack at 0, λ = -w). From λ = 0 qrqp adds one bound per iteration (one sparse
        QR each): at N = 48, ~N iterations per QP."""
        g, _ = self._split(g_c, g_c, n, th)
        viol = (g[:, 1:] > 0).T.ravel()           # rows ordered [g_1; g_2; ...], nc per stage
        w = self.config.slack_weight
        lam_x = np.zeros(self._nw)
        lam_x[self.N:self.N * (1 + self.nc)] = np.where(viol, 0.0, -w)
        return {"lam_x0": lam_x, "lam_g0": np.where(viol, w, 0.0)}

    def _m_args(self, copies: int) -> list:
        """[] without a mismatch input; else [m] (copies = 0) or [m tiled as columns]."""
        if not self._with_m:
            return []
        m = np.asarray(self._m_now, float)
        return [m] if copies == 0 else [np.tile(m, (copies, 1)).T]

    def _shifted_tail(self):
        """u_1..u_{N-1} guess from the last certified plan, shifted by its age, last element held."""
        if self._plan is None:
            return None
        rest = self._plan[1 + self._plan_age:]
        return np.r_[rest, np.full(self.N - 1 - rest.size, self._plan[-1])][:self.N - 1]

    def _split(self, g_c, s_c, n, th):
        cols = slice(n * (self.N + 1), (n + 1) * (self.N + 1))
        return g_c[:, cols] + th[self._theta_map][:, None], s_c[:, cols]

    def _eval(self, x, plan, th):
        """Independent forward simulation: g + θ over i = 0..N and the raw signals."""
        g, s = self._predict(x, plan, *self._m_args(0))
        return np.array(g) + th[self._theta_map][:, None], np.array(s)

    def _fallback(self, t_start, ud, th, flags, failure, status, iters, solve_ms):
        j = self._plan_age + 1
        if self._plan is not None and j < self.N:
            u, kind, self._plan_age = float(self._plan[j]), "plan", j
        else:
            u, kind, j = self.config.fallback_input, "conservative", -1
            self._plan = None
        return self._record(t_start, ud, u, False, kind, j, failure, flags, th, None, None,
                            [] if self._plan is None else list(self._plan), status, iters, solve_ms)

    def _record(self, t_start, ud, u, certified, kind, j, failure, flags, th, g_all, s_all, plan,
                status, iters, solve_ms):
        names = [c.name for c in self.config.constraints]
        if g_all is None:
            slack, pred, gnow, max_slack = {}, {}, {}, float("nan")
        else:
            sl = np.maximum(0.0, g_all[:, 1:])
            slack = {n: sl[r].tolist() for r, n in enumerate(names)}
            pred = {n: s_all[r, 1:].tolist() for r, n in enumerate(names)}
            gnow = {n: float(g_all[r, 0]) for r, n in enumerate(names)}
            max_slack = float(sl.max())
        ud_f = float(ud) if ud is not None and math.isfinite(ud) else float("nan")
        du = float(u - ud_f) if math.isfinite(ud_f) else float("nan")
        return FilterRecord(
            k=self._k, u_d=ud_f, u_applied=float(u), delta_u=du,
            modified=not (math.isfinite(du) and du == 0.0), certified=certified, fallback=kind,
            fallback_step=j, failure=failure, input_flags=list(flags), theta=[float(t) for t in th],
            max_slack=max_slack, slack=slack, predicted=pred, g_now=gnow,
            planned=[float(v) for v in plan], solver_status=status, iterations=iters,
            solve_ms=solve_ms, total_ms=(time.perf_counter() - t_start) * 1e3,
            mismatch=[] if self._m_now is None else [float(v) for v in self._m_now],
            estimate_ms=self._estimate_ms)
