"""Cost-monitor detectors: stationary false-alarm rate (ARL0) and detection delay of the 30 % cut.

    .venv/bin/python bench/monitor_detectors.py [--plant-seeds 10] [--windows 100] [--trials 1000]
        [--scenario paper|paper-robust] [--theta 0.02] [--signal cost|mismatch] [--json FILE]

Two cost sources, the same detectors on both:
- synthetic (iid gamma samples, 48-sample window-mean sd 0.02; `margin_adaptor_node.synthetic`):
  the old table, where the iid assumption of Welch holds;
- plant (`--scenario`, default `paper`; feedback + filter at θ = `--theta`, default 0.02, no adaptor;
  `--deadline-ms` lifts the filter's wall-clock deadline, 0 keeps the scenario's): per seed one stationary run of
  B + `--windows` monitor windows (B = baseline windows) and one run with disturbance_scale 0.7 from
  window B + 10 on (the paper's cut), then 20 windows. The plant's cost is autocorrelated over about an
  hour (the mismatch is held 60 min, the plant's slow modes are hours), which is what breaks the
  band's and Welch's stated rates.
`--signal mismatch`: the plant streams are the filter's one-step mismatch estimate mean |m̂ − 1|
per sample (the monitor's `signal: mismatch`; needs a scenario whose filter estimates it, e.g.
paper-robust) instead of the violation cost; the same runs give both (cached together).
ARL0 = monitored stationary windows / alarms (the detector restarts with a fresh baseline of B
windows after each alarm); 95 % CI of the rate by the exact Poisson interval. Delay = windows after
the cut to the first alarm (1 = the first window after it); "FA 1-10" = seeds with an alarm in the 10
windows before the cut.
"""
from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy import stats


from margin_adaptor_node.monitor import MonitorConfig, check_window
from margin_adaptor_node.synthetic import SyntheticCost, detector_trials

N = 48
VARIANTS = {  # name -> MonitorConfig overrides
    "band (paper)": {"detector": "band"},
    "welch": {"detector": "welch"},
    "welch, B=4": {"detector": "welch", "baseline_windows": 4},
    "batch_t, B=4": {"detector": "batch_t", "baseline_windows": 4},
    "cusum, B=4": {"detector": "cusum", "baseline_windows": 4},
    "cusum, B=4, α=0.02": {"detector": "cusum", "baseline_windows": 4, "alpha": 0.02},
    "cusum, B=6": {"detector": "cusum", "baseline_windows": 6},
    "cusum, B=6, batch 24": {"detector": "cusum", "baseline_windows": 6, "batch_len": 24},
    "batch_t, B=6, batch 24": {"detector": "batch_t", "baseline_windows": 6, "batch_len": 24},
    "cusum, B=6, batch 48": {"detector": "cusum", "baseline_windows": 6, "batch_len": 48},
    "cusum log, B=4": {"detector": "cusum", "baseline_windows": 4, "scale": "log"},
    "cusum log clip 2, B=4": {"detector": "cusum", "baseline_windows": 4, "scale": "log", "cusum_clip": 2.0},
    "cusum log clip 2, B=6": {"detector": "cusum", "baseline_windows": 6, "scale": "log", "cusum_clip": 2.0},
    "cusum log clip 2, k=1": {"detector": "cusum", "baseline_windows": 4, "scale": "log", "cusum_clip": 2.0,
                              "cusum_k": 1.0},
    "cusum log down, B=4": {"detector": "cusum", "baseline_windows": 4, "scale": "log", "sides": "down"},
    "cusum log clip 3, B=4": {"detector": "cusum", "baseline_windows": 4, "scale": "log", "cusum_clip": 3.0},
    "cusum log k=1, B=4": {"detector": "cusum", "baseline_windows": 4, "scale": "log", "cusum_k": 1.0},
}


def _plant_run(job):
    from glyco_guard.loop.closed_loop import Event
    from glyco_guard.experiments.case_study import run_fixed, scenario_config
    seed, samples, change_at, scenario, theta, deadline_ms = job
    cfg = scenario_config(scenario)
    if deadline_ms:
        cfg["safety_filter"]["deadline_ms"] = float(deadline_ms)
    ev = [Event(parameter="disturbance_scale", value=0.7, at_sample=change_at)] if change_at else []
    tr = run_fixed(cfg, seed, samples, use_filter=True, theta=theta, events=ev)
    return np.stack([np.asarray(tr["cost"], float), np.asarray(tr["mismatch_deviation"], float)])


def plant_streams(seeds, windows: int, b_max: int, jobs: int = 2, cache: Path | None = None,
                  scenario: str = "paper", theta: float = 0.02, deadline_ms: float = 0.0,
                  signal: str = "cost"):
    """Stationary and cut streams of `signal` per seed (cost and mismatch cached together in
    `cache`, an .npz, keyed by the arguments)."""
    row = {"cost": 0, "mismatch": 1}[signal]
    key = f"v2-{list(seeds)}-{windows}-{b_max}"
    if (scenario, theta, deadline_ms) != ("paper", 0.02, 0.0):
        key += f"-{scenario}-{theta}-{deadline_ms}"
    if cache is not None and cache.exists():
        z = np.load(cache, allow_pickle=False)
        if str(z["key"]) == key:
            return [s[row] for s in z["st"]], [s[row] for s in z["ch"]]
    extra = (scenario, theta, deadline_ms)
    stationary = [(s, (b_max + windows) * N, None, *extra) for s in seeds]
    # one stream per seed with the cut after b_max + 10 windows (every B ends its baseline there)
    change = [(s, (b_max + 10 + 20) * N, (b_max + 10) * N, *extra) for s in seeds]
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        st = list(ex.map(_plant_run, stationary + change))
    st, ch = st[:len(seeds)], st[len(seeds):]
    if cache is not None:
        np.savez(cache, key=key, st=np.array(st), ch=np.array(ch))
    return [s[row] for s in st], [s[row] for s in ch]


def stationary_alarms(stream, cfg: MonitorConfig) -> tuple[int, int]:
    """(alarms, monitored windows) over one stationary stream, re-baselining after every alarm."""
    wins = stream[: len(stream) // N * N].reshape(-1, N)
    b, i, alarms, monitored = cfg.baseline_windows, 0, 0, 0
    while i + b < len(wins):
        baseline, i, prev = wins[i:i + b].ravel(), i + b, []
        while i < len(wins):
            d = check_window(baseline, wins[i], cfg, prev)
            i, monitored = i + 1, monitored + 1
            if d.triggered:
                alarms += 1
                break
            prev.append(d.J_monitor)
    return alarms, monitored


def change_delay(stream, cfg: MonitorConfig, b_max: int) -> tuple[int, int | None]:
    """(alarms in the 10 windows before the cut, windows after the cut to the first alarm)."""
    wins = stream.reshape(-1, N)
    b = cfg.baseline_windows
    start = b_max - b                     # the baseline ends where it ends for the largest B
    baseline, prev, before = wins[start:b_max].ravel(), [], 0
    for k in range(10):
        d = check_window(baseline, wins[b_max + k], cfg, prev)
        before += d.triggered
        prev = [] if d.triggered else prev + [d.J_monitor]
    for k in range(20):
        d = check_window(baseline, wins[b_max + 10 + k], cfg, prev)
        prev.append(d.J_monitor)
        if d.triggered:
            return before, k + 1
    return before, None


def surrogate_streams(n: int, windows: int, b_max: int, seed: int, held_sd: float = 0.6,
                      white_sd: float = 0.3, hold: int = 12):
    """Autocorrelated stand-in for the plant's cost: J·(1 + ν_h) + white, ν_h held for `hold`
    samples (the plant's 60-min mismatch), window-mean sd ≈ J·held_sd/2 ≈ 0.3 at J = 1; the cut
    multiplies mean and noise by 0.7. Cheap, so ARL0 can be measured over thousands of windows."""
    rng = np.random.default_rng(seed)

    def stream(k, scale_from=None):
        m = k // hold + 1
        held = np.repeat(rng.uniform(-np.sqrt(3), np.sqrt(3), m) * held_sd, hold)[:k]
        c = 1.0 + held + rng.normal(0, white_sd, k)
        if scale_from is not None:
            c[scale_from:] *= 0.7
        return np.maximum(c, 0.0)
    st = [stream((b_max + windows) * N) for _ in range(n)]
    ch = [stream((b_max + 30) * N, (b_max + 10) * N) for _ in range(n)]
    return st, ch


def evaluate(st, ch, b_max, label, out_rows, unit: str = "streams", keep_delays: bool = False) -> float:
    """ARL0 on the stationary streams `st`, false alarms and delay on the change streams `ch`, per
    detector variant: printed and appended to out_rows; returns the streams' window-mean sd."""
    sds = [float(np.std(s[: len(s) // N * N].reshape(-1, N).mean(axis=1), ddof=1)) for s in st]
    print(f"\n{label}: {len(st)} streams, window-mean sd {np.mean(sds):.3f} "
          f"(mean cost {np.mean([s.mean() for s in st]):.3f})")
    print(f"{'detector':22} {'alarms/windows':>14} {'ARL0 [95% CI]':>22} {'FA 1-10 ' + unit:>15} "
          f"{'delay median':>12} {'missed':>6}")
    for name, ov in VARIANTS.items():
        cfg = MonitorConfig(**ov)
        al = mon = 0
        for s in st:
            x, y = stationary_alarms(s[(b_max - cfg.baseline_windows) * N:], cfg)
            al, mon = al + x, mon + y
        lo, hi = poisson_ci(al, mon)
        arl = mon / al if al else float("inf")
        res = [change_delay(s, cfg, b_max) for s in ch]
        fa = sum(r[0] > 0 for r in res)
        delays = [r[1] for r in res]
        med = float(np.median([d if d is not None else 99 for d in delays]))
        missed = sum(d is None for d in delays)
        row = {"source": label, "name": name, "config": ov, "alarms": al, "windows": mon,
               "arl0": arl, "arl0_ci95": [1 / hi, (1 / lo) if lo else None],
               f"{unit}_with_false_alarm_in_1_10": fa, unit: len(ch),
               "delay_median": med, "missed": missed, "window_mean_sd": float(np.mean(sds))}
        if keep_delays:
            row["delays"] = delays
        out_rows.append(row)
        ci_hi = "inf" if not lo else f"{1 / lo:.0f}"
        print(f"{name:22} {al:6d}/{mon:<7d} {arl:8.1f} [{1 / hi:5.1f}, {ci_hi:>5}] "
              f"{fa:>8d}/{len(ch):<6d} {med:12.1f} {missed:6d}", flush=True)
    return float(np.mean(sds))


def poisson_ci(k: int, t: float) -> tuple[float, float]:
    lo = stats.chi2.ppf(0.025, 2 * k) / 2 if k else 0.0
    hi = stats.chi2.ppf(0.975, 2 * k + 2) / 2
    return lo / t, hi / t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000, help="synthetic trials")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant-seeds", type=int, default=10, help="0: synthetic only")
    ap.add_argument("--windows", type=int, default=100, help="stationary plant windows per seed")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scenario", default="paper", help="plant streams: scenario file")
    ap.add_argument("--theta", type=float, default=0.02, help="plant streams: the filter's fixed θ")
    ap.add_argument("--deadline-ms", type=float, default=0.0, help="plant streams: filter deadline (0: the scenario's)")
    ap.add_argument("--signal", choices=("cost", "mismatch"), default="cost",
                    help="plant streams: what the monitor watches")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/glyco_guard_monitor_streams.npz"),
                    help="plant streams cache (.npz); reused when seeds/windows/B match")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--surrogate", type=int, default=0,
                    help="also N autocorrelated surrogate streams (hour-held noise, plant-like window sd)")
    a = ap.parse_args(argv)
    out = {"synthetic": [], "plant": []}
    cost = SyntheticCost(window_sd=0.02)
    print("synthetic iid cost (window-mean sd 0.02), 30 % drop")
    print(f"{'detector':22} {'FA/100 win':>10} {'mean delay':>10} {'missed':>6}")
    for name, ov in ({} if a.no_synthetic else VARIANTS).items():
        r = detector_trials(cost, cost.theta_opt, MonitorConfig(**ov), np.random.default_rng(a.seed),
                            n_trials=a.trials, drop=0.3)
        out["synthetic"].append({"name": name, **r})
        print(f"{name:22} {r['false_alarms_per_100_windows']:10.2f} "
              f"{r['detection_delay_mean'] or float('nan'):10.2f} {r['missed']:6d}", flush=True)
    if a.surrogate:
        b_max = max(MonitorConfig(**ov).baseline_windows for ov in VARIANTS.values())
        out["surrogate"] = []
        st, ch = surrogate_streams(a.surrogate, a.windows, b_max, a.seed)
        evaluate(st, ch, b_max, "autocorrelated surrogate (hour-held noise)", out["surrogate"])
    if a.plant_seeds:
        import time
        seeds = list(range(1, a.plant_seeds + 1))
        b_max = max(MonitorConfig(**ov).baseline_windows for ov in VARIANTS.values())
        t0 = time.perf_counter()
        st, ch = plant_streams(seeds, a.windows, b_max, a.jobs, a.cache, a.scenario, a.theta, a.deadline_ms,
                               a.signal)
        wall = time.perf_counter() - t0
        out["plant_window_mean_sd"] = evaluate(
            st, ch, b_max, f"plant `{a.scenario}` {a.signal}, filter θ = {a.theta}, seeds {seeds[0]}-{seeds[-1]} "
            f"(streams {wall:.0f} s)", out["plant"], unit="seeds", keep_delays=True)
        out["plant_streams"] = {"scenario": a.scenario, "signal": a.signal, "theta": a.theta,
                                "deadline_ms": a.deadline_ms,
                                "seeds": seeds, "windows": a.windows, "wall_s": wall}
    if a.json:
        a.json.write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
