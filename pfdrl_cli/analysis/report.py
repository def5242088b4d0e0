"""Build the compare report (Table 1, Figs 2-4) from compact results files alone.

`build_report(results)` returns a JSON-ready dict; `write_report(report, out)` writes report.json,
report.md and curves.csv; `write_figures(results, report, out)` draws the PNG figures (extra
[plot]). Definitions are in docs/compare.md.
"""

from __future__ import annotations

import csv
import json
import re
from collections import defaultdict
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pfdrl_cli.analysis import metrics as mt
from pfdrl_cli.analysis.grid import RunResult
from pfdrl_cli.learn.algos import BASELINES, PROPOSED, algorithm  # the registry's roles in Table 1

# the federated baseline (eqs 14-15 alone, F-MADDPG): the one that tells what personalisation adds
FULL_AVERAGING = next(b for b in BASELINES if algorithm(b).federated)


def reference() -> dict[str, Any]:
    return json.loads((resources.files("pfdrl_cli") / "data" / "reference" / "paper.json").read_text())


def _period(label: str) -> int | None:
    """The aggregation period of a period sweep's label (`f-maddpg-agg16` -> 16), else None."""
    m = re.search(r"-agg(\d+)$", label)
    return int(m.group(1)) if m else None


def _pf_label(labels: list[str]) -> str | None:
    """Table 1's PF-MADDPG: the default alpha (0.7) run, else alpha 0.7 of a sweep, else in a
    period sweep the smallest period, else any."""
    for cand in (PROPOSED, f"{PROPOSED}-a0.7"):
        if cand in labels:
            return cand
    pf = [lb for lb in labels if lb.startswith(PROPOSED)]
    return min(pf, key=lambda lb: (_period(lb) or 0, lb)) if pf else None


def _baseline_label(base: str, pf: str, labels: list[str]) -> str | None:
    """The group Table 1 sets `pf` against for `base`: in a period sweep the baseline at pf's
    period (`f-maddpg-agg4` for `pf-maddpg-agg4`), else the plain one; None if neither ran."""
    period = _period(pf)
    for cand in ([f"{base}-agg{period}"] if period is not None else []) + [base]:
        if cand in labels:
            return cand
    return None


CURVES = ("greedy", "training")  # the headline curve when every run of a scenario has it, else the next


def run_curves(r: RunResult) -> dict[str, mt.Curve]:
    """A run's curves: "training" (one point per training episode, with exploration noise) always,
    "greedy" (the noise-free actors on the held-out worlds every K episodes) when it logged them."""
    curves = {"training": mt.Curve(np.arange(len(r.returns)), r.curve[:, None], r.warmup_episodes)}
    if r.eval_return is not None and r.eval_episode is not None:
        curves["greedy"] = mt.Curve(np.asarray(r.eval_episode), r.eval_return.mean(axis=2))
    return curves


def headline_curve(runs: list[RunResult]) -> str:
    """The curve Table 1 and Fig. 2 use for these runs: the first of CURVES that every run has."""
    have = [set(run_curves(r)) for r in runs]
    return next(kind for kind in CURVES if all(kind in h for h in have))


def _curve_stats(curves: list[mt.Curve], episodes: int, convergence: str, target: float | None) -> dict[str, Any]:
    """Average return, rliable's IQM, T_conv and the Fig. 2 points of one group's curves (one per seed)."""
    common = curves[0].episode
    for c in curves[1:]:
        common = np.intersect1d(common, c.episode)
    curves = [c.at(common) for c in curves]  # one episode per point, the same in every seed
    K = len(common)
    final = np.array([mt.final_return(c.values) for c in curves])
    conv: list[int | None]
    if convergence == "threshold" and target is not None:
        status = None
        conv = [mt.threshold_episode(c.values, target, c.episode, warmup_episodes=c.warmup_episodes) for c in curves]
    else:
        cs = [mt.convergence_episode(c.values, c.episode, warmup_episodes=c.warmup_episodes) for c in curves]
        conv, status = [c.episode for c in cs], [c.status for c in cs]
    k = max(1, int(round(K * mt.TAIL)))  # the average return's points: their episodes are the IQM's scores
    iqm, iqm_lo, iqm_hi = mt.iqm_ci(np.stack([c.scores[-k:].ravel() for c in curves]))  # [S, k W]
    pts = [mt.curve_points(c.values, c.episode) for c in curves]
    blocks = np.stack([v for _, v in pts])  # [S, P]
    conv_vals = np.array([c for c in conv if c is not None], dtype=np.float64)
    return {
        "episodes": episodes,  # the training budget: an unconverged seed's bound on T_conv
        "final_return": mt.summarize(final),
        "final_return_per_seed": final.tolist(),
        "iqm": {"value": iqm, "ci_low": iqm_lo, "ci_high": iqm_hi, "scores_per_seed": k * curves[0].scores.shape[1]},
        "convergence_episode": mt.summarize(conv_vals) if len(conv_vals) else {"n": 0},
        "convergence_per_seed": conv,
        "convergence_status_per_seed": status,
        "curve_blocks": {"episode": pts[0][0].tolist(), "mean": blocks.mean(0).tolist(),
                         "min": blocks.min(0).tolist(), "max": blocks.max(0).tolist()},
    }


def _group_stats(runs: list[RunResult], curve: str, convergence: str,
                 target: dict[str, float] | None) -> dict[str, Any]:
    """One algorithm's statistics: `curve`'s metrics at the top level, the training-return ones
    also under "training" when the headline is the greedy curve."""
    T = min(len(r.returns) for r in runs)
    by_kind = {kind: _curve_stats([run_curves(r)[kind] for r in runs], T, convergence,
                                  None if target is None else target[kind])
               for kind in dict.fromkeys((curve, "training"))}
    k = max(1, int(round(T * 0.1)))
    per_uav = np.array([r.returns[:T][-k:].mean(axis=0) for r in runs])  # [S, N]
    has_local = all(r.local_return is not None for r in runs)
    local = np.array([r.local_return[:T][-k:].mean(axis=0) for r in runs  # type: ignore[index]
                      ]) if has_local else None  # [S, N]
    rate = np.array([r.avg_rate_bps[:T][-k:].mean() for r in runs])
    energy = np.array([r.energy_j[:T][-k:].sum(axis=1).mean() for r in runs])
    viol = np.array([r.violations[:T][-k:].sum(axis=1).mean() for r in runs])
    out: dict[str, Any] = {
        "seeds": [r.cell.seed for r in runs],
        "curve": curve,
        **by_kind[curve],
        "training": by_kind["training"] if curve != "training" else None,
        "warmup_episodes": [r.warmup_episodes for r in runs],
        "per_uav_return": per_uav.mean(axis=0).tolist(),
        "per_uav_return_per_seed": per_uav.tolist(),
        "per_uav_local_return": None if local is None else local.mean(axis=0).tolist(),
        "per_uav_local_return_per_seed": None if local is None else local.tolist(),
        "avg_rate_bps": mt.summarize(rate),
        "energy_j": mt.summarize(energy),
        "violations": mt.summarize(viol),
        "wall_s": float(sum(r.wall_s for r in runs)),
        "algo": runs[0].cell.algo,
        "alpha": runs[0].cell.alpha,
    }
    traces = [np.asarray(r.alpha_trace, dtype=np.float64) for r in runs if r.alpha_trace is not None]
    if traces:  # apf-maddpg: alpha_n [T, N] per seed
        out["alpha_final"] = np.mean([t[-1] for t in traces], axis=0).tolist()
        out["alpha_blocks"] = _alpha_blocks(traces)
    return out


def _alpha_blocks(traces: list[np.ndarray]) -> dict[str, list[float]]:
    """The learned alpha (mean over agents and seeds, and its min / max over them) at 10 points."""
    T = min(len(t) for t in traces)
    at = sorted({0, T - 1, *range(max(T // 10 - 1, 0), T, max(T // 10, 1))})
    stack = np.stack([t[:T] for t in traces])  # [seeds, T, N]
    return {"episode": at, "mean": stack[:, at].mean((0, 2)).tolist(), "min": stack[:, at].min((0, 2)).tolist(),
            "max": stack[:, at].max((0, 2)).tolist()}


def _gains(new: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """Return gain, convergence-rate gain (CIs) and P(improvement) of two groups' curve statistics."""
    fn, fb = np.array(new["final_return_per_seed"]), np.array(base["final_return_per_seed"])
    g, lo, hi = mt.gain_ci(fn, fb, "return")
    res: dict[str, Any] = {
        "return_gain": g, "return_gain_ci": [lo, hi],
        "probability_of_improvement": mt.probability_of_improvement(fn, fb),
        "converged_seeds": [_converged(new), _converged(base)],
        "seeds": [len(fn), len(fb)],
        "convergence_gain": None, "convergence_gain_ci": None, "convergence_gain_bound": None,
    }
    # A seed that has not converged within the budget T enters at T: a lower bound on its T_conv
    # (right-censored). Then the gain is a bound: a lower one when only the baseline has such
    # seeds, an upper one when only the new algorithm has them, and none when both do.
    cn, cb = _censored(new), _censored(base)
    short_new, short_base = _converged(new) < len(cn), _converged(base) < len(cb)
    if len(cn) and len(cb) and cn.mean() > 0 and not (short_new and short_base):
        cg, clo, chi = mt.gain_ci(cn, cb, "convergence")
        res.update(convergence_gain=cg, convergence_gain_ci=[clo, chi],
                   convergence_gain_bound="upper" if short_new else "lower" if short_base else None)
    return res


def _pair(new: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    res = _gains(new, base)
    res["training"] = _gains(new["training"], base["training"]) if new["training"] and base["training"] else None
    un, ub = np.array(new["per_uav_return_per_seed"]), np.array(base["per_uav_return_per_seed"])
    res["per_uav_return_gain"] = [mt.return_gain(float(un[:, n].mean()), float(ub[:, n].mean()))
                                  for n in range(un.shape[1])]
    res["per_uav_return_gain_ci"] = [list(mt.gain_ci(un[:, n], ub[:, n], "return")[1:]) for n in range(un.shape[1])]
    res["per_uav_local_return_gain"] = res["per_uav_local_return_gain_ci"] = None
    if new["per_uav_local_return_per_seed"] is not None and base["per_uav_local_return_per_seed"] is not None:
        ln, lb = np.array(new["per_uav_local_return_per_seed"]), np.array(base["per_uav_local_return_per_seed"])
        res["per_uav_local_return_gain"] = [mt.return_gain(float(ln[:, n].mean()), float(lb[:, n].mean()))
                                            for n in range(ln.shape[1])]
        res["per_uav_local_return_gain_ci"] = [list(mt.gain_ci(ln[:, n], lb[:, n], "return")[1:])
                                               for n in range(ln.shape[1])]
    return res


def _censored(st: dict[str, Any]) -> np.ndarray:
    """Per-seed T_conv with seeds that have not converged set to the budget (episodes)."""
    return np.array([st["episodes"] if c is None else c for c in st["convergence_per_seed"]], dtype=np.float64)


def _converged(st: dict[str, Any]) -> int:
    return sum(c is not None for c in st["convergence_per_seed"])


def _sweep_alpha(label: str, st: dict[str, Any], labels: list[str]) -> float | None:
    """The alpha of a pf-maddpg group in an alpha sweep; plain `pf-maddpg` runs used the default.
    Groups of an aggregation-period sweep (`-agg<P>`) are not part of it."""
    swept = [lb for lb in labels if lb.startswith("pf-maddpg-a") and "-agg" not in lb]
    if "-agg" in label:
        return None
    if label in swept:
        return float(st["alpha"])
    if label == "pf-maddpg" and swept and "pf-maddpg-a0.7" not in labels:
        from pfdrl_cli.learn.config import LearnerConfig

        return LearnerConfig().alpha
    return None


def scenario_context(runs: list[RunResult]) -> dict[str, Any] | None:
    """What the study sets the gains against, for a scenario whose results store it: its
    heterogeneity knob, the nearest heuristic's mean return on the greedy evaluation's worlds (the
    first W standard evaluation worlds, as `pfdrl scenarios --headroom` plays them) and eq 7's
    analytic upper bound; headroom = 1 - nearest / bound, the share of the ceiling the heuristic
    leaves. None when no results file holds its scenario. (Playing nearest takes well under a second
    per scenario.)"""
    from pfdrl_cli.analysis.headroom import baseline_returns, upper_bound
    from pfdrl_cli.rollout import DEFAULT_EVAL_WORLDS, EVAL_SEED
    first = next((r for r in runs if r.scenario is not None), None)
    if first is None:
        return None
    sc = first.scenario
    worlds = first.eval_return.shape[1] if first.eval_return is not None else DEFAULT_EVAL_WORLDS
    from pfdrl_cli.limits import check_rollout

    check_rollout(sc, envs=min(worlds, 16), episodes=worlds, seed=EVAL_SEED)  # a results file is data
    nearest, bound = float(baseline_returns(sc, "nearest", worlds).mean()), upper_bound(sc)
    return {"scenario": first.cell.scenario, "heterogeneity": float(sc.heterogeneity), "worlds": int(worlds),
            "nearest": nearest,
            "upper_bound": bound, "nearest_fraction": nearest / bound, "headroom": 1.0 - nearest / bound}


def _vs_nearest(stats: dict[str, Any], nearest: float) -> dict[str, Any]:
    """Each group's greedy average return against the nearest heuristic's on the same worlds: the gain
    of the mean over seeds, its 95% bootstrap CI (over seeds; nearest is one fixed number) and how
    many seeds end above it."""
    out = {}
    for label, st in stats.items():
        fr, per_seed = st["final_return"], np.array(st["final_return_per_seed"])
        out[label] = {"return_gain": mt.return_gain(fr["mean"], nearest),
                      "return_gain_ci": [mt.return_gain(fr["ci_low"], nearest), mt.return_gain(fr["ci_high"], nearest)],
                      "seeds_above": int((per_seed > nearest).sum()), "seeds": int(len(per_seed))}
    return out


def _communication(groups: dict[str, list[RunResult]], stats: dict[str, Any]) -> dict[str, Any]:
    """Return against federated bytes (the price of federation): per group its aggregation period
    (None when its runs differ in it, e.g. pooled from several --from directories), the mean bytes
    up and down of a run (all agents) and its average return. An algorithm that does not
    communicate counts 0 bytes; a federated group whose runs did not all record their bytes is
    listed under "unrecorded". Empty unless some federated group recorded its bytes."""
    from pfdrl_cli.learn.algos import algorithm

    rows: dict[str, Any] = {}
    unrecorded = []
    for label, runs in groups.items():
        federated = algorithm(runs[0].cell.algo).federated
        totals = [t for r in runs if (t := r.comm_total_bytes if federated else 0.0) is not None]
        if len(totals) < len(runs):
            unrecorded.append(label)
            continue
        periods = {r.aggregate_every for r in runs}
        rows[label] = {"algo": runs[0].cell.algo, "aggregate_every": periods.pop() if len(periods) == 1 else None,
                       "comm_bytes": float(np.mean(totals)), "final_return": stats[label]["final_return"]}
    if not any(r["comm_bytes"] > 0 for r in rows.values()):
        return {}
    # what personalisation adds at each price: the proposed algorithm against full averaging
    # (F-MADDPG) at the same aggregation period, over the seeds' average returns
    full = {r["aggregate_every"]: lb for lb, r in rows.items() if r["algo"] == FULL_AVERAGING}
    for label, r in rows.items():
        base = full.get(r["aggregate_every"]) if r["algo"] == PROPOSED and r["aggregate_every"] else None
        r["vs_full_averaging"] = None
        if base is not None:
            g, lo, hi = mt.gain_ci(np.array(stats[label]["final_return_per_seed"]),
                                   np.array(stats[base]["final_return_per_seed"]), "return")
            r["vs_full_averaging"] = {"baseline": base, "return_gain": g, "return_gain_ci": [lo, hi]}
    return {"groups": rows, "unrecorded": sorted(unrecorded)}


def _study(scenarios: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per scenario with a Table 1 and a context: the proposed algorithm's gains against each
    baseline next to the scenario's heterogeneity and headroom (what the study's figures plot)."""
    rows = []
    for label, s in scenarios.items():
        if s["context"] is None or not s["table1"]:
            continue
        rows.append({"scenario": label, "base": s["context"]["scenario"], "pf_label": s["pf_label"],
                     "heterogeneity": s["context"]["heterogeneity"],
                     "headroom": s["context"]["headroom"], "nearest_fraction": s["context"]["nearest_fraction"],
                     "vs": {base: {"return_gain": p["return_gain"], "return_gain_ci": p["return_gain_ci"]}
                            for base, p in s["table1"].items()},
                     "vs_nearest": (s["vs_nearest"] or {}).get(s["pf_label"])})
    return rows


def build_report(results: list[RunResult], convergence: str = "relative") -> dict[str, Any]:
    by_sc: dict[str, dict[str, list[RunResult]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        by_sc[r.cell.scenario_label][r.cell.label].append(r)
    ref = reference()
    scenarios: dict[str, Any] = {}
    for sc_label, groups in sorted(by_sc.items()):
        for runs in groups.values():
            runs.sort(key=lambda r: r.cell.seed)
        curve = headline_curve([r for runs in groups.values() for r in runs])
        target = None
        if convergence == "threshold":  # per curve, the lowest final level that every algorithm reaches
            target = {kind: min(float(np.mean([mt.final_return(run_curves(r)[kind].values) for r in runs]))
                                for runs in groups.values()) for kind in dict.fromkeys((curve, "training"))}
        stats = {label: _group_stats(runs, curve, convergence, target) for label, runs in sorted(groups.items())}
        labels = list(stats)
        pf = _pf_label(labels)
        vs_maddpg = {lb: _pair(stats[lb], stats["maddpg"]) for lb in labels if lb != "maddpg" and "maddpg" in stats}
        table1 = {}
        if pf is not None:  # PF-MADDPG against MADDPG is already in vs_maddpg (same pair, same bootstrap)
            for base in BASELINES:
                base_label = _baseline_label(base, pf, labels)
                if base_label is not None:
                    table1[base] = vs_maddpg[pf] if base_label == "maddpg" else _pair(stats[pf], stats[base_label])
        pairs = {f"{a} vs {b}": {"probability_of_improvement": mt.probability_of_improvement(
            np.array(stats[a]["final_return_per_seed"]), np.array(stats[b]["final_return_per_seed"])),
            "return_gain": mt.return_gain(stats[a]["final_return"]["mean"], stats[b]["final_return"]["mean"])}
            for a in labels for b in labels if a != b}
        sweep_alphas = {lb: _sweep_alpha(lb, stats[lb], labels) for lb in labels}
        alpha_sweep = {str(a): {**stats[lb]["final_return"], "label": lb} for lb, a in sweep_alphas.items()
                       if a is not None}
        users = results_users(groups)
        context = scenario_context([r for runs in groups.values() for r in runs])
        scenarios[sc_label] = {
            "users": users,
            "pf_label": pf,
            "curve": curve,
            "convergence_target": None if target is None else target[curve],
            "training_convergence_target": None if target is None or curve == "training" else target["training"],
            "algorithms": stats,
            "table1": table1,
            "pairs": pairs,
            "alpha_sweep": alpha_sweep,
            "vs_maddpg": vs_maddpg,
            "paper_table1": ref["table1"].get(str(users)) if users is not None else None,
            "context": context,
            # only the greedy curve plays the worlds nearest plays, without noise
            "vs_nearest": _vs_nearest(stats, context["nearest"]) if context and curve == "greedy" else None,
            "communication": _communication(groups, stats),
        }
    return {"convergence": convergence, "scenarios": scenarios, "reference": ref, "study": _study(scenarios),
            "runs": len(results), "wall_s": float(sum(r.wall_s for r in results))}


def results_users(groups: dict[str, list[RunResult]]) -> int | None:
    """The paper's user count a group's results are set against (its Table 1 column), or None:
    `--users N` runs, and the presets of the paper's section IV set-up, `paper-N` (hotspots) and
    `iid-N` ("M randomly distributed ground users")."""
    for runs in groups.values():
        for r in runs:
            if r.cell.users is not None:
                return int(r.cell.users)
            m = re.fullmatch(r"(?:paper|iid)-(\d+)", r.cell.scenario)
            if m:
                return int(m.group(1))
    return None


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:+.1f}%"


def _ci(ci: list[float] | None) -> str:
    return "" if not ci else f" [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"


def _conv_gain(p: dict[str, Any]) -> str:
    """A convergence-rate gain with its CI; >= / <= where seeds that have not converged make it a bound."""
    if p["convergence_gain"] is None:
        (cn, cb), (sn, sb) = p["converged_seeds"], p["seeds"]
        return f"n/a (converged: {cn}/{sn} and {cb}/{sb} seeds)"
    bound = {"lower": ">= ", "upper": "<= ", None: ""}[p["convergence_gain_bound"]]
    return f"{bound}{_pct(p['convergence_gain'])}{_ci(p['convergence_gain_ci'])}"


def _t_conv(st: dict[str, Any]) -> str:
    """Mean T_conv over the converged seeds (k/n), and why the others did not converge."""
    ce, n = st["convergence_episode"], len(st["convergence_per_seed"])
    why = [w for w in st["convergence_status_per_seed"] or [] if w != "converged"]
    reasons = "".join(f"; {why.count(w)} {w}" for w in ("not settled", "flat", "too short") if w in why)
    return f"{ce['mean']:.0f} ({ce['n']}/{n}{reasons})" if ce.get("n") else f"- (0/{n}{reasons})"


def _return(fr: dict[str, Any]) -> str:
    return f"{fr['mean']:.2f} [{fr['ci_low']:.2f}, {fr['ci_high']:.2f}]"


def _training_gains(p: dict[str, Any]) -> str:
    """The training-return gains of a pair as two more table cells ("" without a greedy headline)."""
    t = p.get("training")
    return "" if not t else f" {_pct(t['return_gain'])}{_ci(t['return_gain_ci'])} | {_conv_gain(t)} |"


CURVE_NAMES = {"greedy": "greedy evaluation (the actors without noise on the held-out worlds)",
               "training": "training returns (with exploration noise)"}


def render_markdown(report: dict[str, Any], command: str = "", wall_s: float | None = None) -> str:
    lines = ["# pfdrl compare report", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    if wall_s is not None:
        lines += [f"Wall time: {wall_s:.1f} s (training time summed over runs: {report['wall_s']:.1f} s)", ""]
    lines += ["Definitions (docs/compare.md): the curve is the greedy evaluation when every run of a scenario logged "
              "one, else the training returns; average return = mean return per UAV over the curve's last 10% of "
              "points; IQM = interquartile mean of the runs x episodes of those points, 95% stratified-bootstrap CI "
              "over runs (rliable); T_conv = first episode from which the curve's 10-episode points stay within 10% "
              "of |final - start| of the final level, the start being the first point after the warm-up, and only "
              "if they stay there over the last 20% of the points and the range exceeds twice the points' noise "
              f"(`--convergence {report['convergence']}`); return gain = (R_pf - R_base)/|R_base|; convergence-rate "
              "gain = T_base/T_pf - 1, seeds that have not converged counted at the budget, so >= / <= mark a bound; "
              "95% percentile-bootstrap CIs over seeds; P(improvement) = Mann-Whitney U / (n m).", ""]
    for sc_label, s in report["scenarios"].items():
        greedy = s["curve"] != "training"
        warm = sorted({w for st in s["algorithms"].values() for w in st["warmup_episodes"]})
        warmup = ("no warm-up episodes" if warm == [0] else f"the first {' / '.join(map(str, warm))} training "
                  "episodes are warm-up (left out of the training curve's start level)")
        lines += [f"## {sc_label}" + (f" ({s['users']} users)" if s["users"] else ""), "",
                  f"Curve: {CURVE_NAMES[s['curve']]}" + ("; the training-return figures are the `training` columns"
                                                         if greedy else "") + f"; {warmup}.", ""]
        extra = " training return (95% CI) | training T_conv (converged) |" if greedy else ""
        lines += ["| algorithm | seeds | average return (95% CI) | IQM [95% CI] | T_conv (converged) | objective 6a "
                  "(Mbit/s) | violations/episode |" + extra, "| --- " * (7 + 2 * greedy) + "|"]
        for label, st in s["algorithms"].items():
            fr, q = st["final_return"], st["iqm"]
            row = (f"| {label} | {fr['n']} | {_return(fr)} | {q['value']:.2f} [{q['ci_low']:.2f}, {q['ci_high']:.2f}] "
                   f"| {_t_conv(st)} | {st['avg_rate_bps']['mean'] / 1e6:.3f} | {st['violations']['mean']:.1f} |")
            if greedy:
                row += f" {_return(st['training']['final_return'])} | {_t_conv(st['training'])} |"
            lines.append(row)
        lines.append("")
        if s["table1"]:
            paper = s.get("paper_table1") or {}
            extra = " training return gain [95% CI] | training convergence-rate gain [95% CI] |" if greedy else ""
            lines += [f"Table 1 layout: {s['pf_label']} against each baseline (paper's numbers alongside).", "",
                      "| baseline | return gain [95% CI] | paper | convergence-rate gain [95% CI] | paper "
                      "| P(improvement) |" + extra, "| --- " * (6 + 2 * greedy) + "|"]
            for base, p in s["table1"].items():
                pp = paper.get(base, {})
                lines.append(f"| {base} | {_pct(p['return_gain'])}{_ci(p['return_gain_ci'])} | "
                             f"{_pct(pp.get('return_gain'))} | {_conv_gain(p)} | {_pct(pp.get('convergence_gain'))} | "
                             f"{p['probability_of_improvement']:.2f} |" + _training_gains(p))
            lines.append("")
            if "maddpg" in s["table1"]:
                t = s["table1"]["maddpg"]
                lines += ["Per-UAV return gain over MADDPG (Fig. 3, training episodes; the paper: 13-18%). Eq 7 pays "
                          "every UAV the team mean, so the returns differ only by each UAV's own penalties; the local "
                          "return splits the same reward by who earned it (docs/compare.md):", "",
                          "| UAV | return gain [95% CI] | local return gain [95% CI] |", "| --- | --- | --- |"]
                local, local_ci = t.get("per_uav_local_return_gain"), t.get("per_uav_local_return_gain_ci")
                for n, x in enumerate(t["per_uav_return_gain"]):
                    loc = ("n/a (no local return in the results)" if local is None
                           else f"{_pct(local[n])}{_ci(local_ci[n])}")
                    lines.append(f"| {n} | {_pct(x)}{_ci(t['per_uav_return_gain_ci'][n])} | {loc} |")
                lines.append("")
        if s.get("vs_maddpg"):
            extra = " training return gain [95% CI] | training convergence-rate gain [95% CI] |" if greedy else ""
            lines += ["Every algorithm against MADDPG:", "",
                      "| algorithm | return gain [95% CI] | convergence-rate gain [95% CI] | P(improvement) |" + extra,
                      "| --- " * (4 + 2 * greedy) + "|"]
            for label, p in s["vs_maddpg"].items():
                lines.append(f"| {label} | {_pct(p['return_gain'])}{_ci(p['return_gain_ci'])} | {_conv_gain(p)} | "
                             f"{p['probability_of_improvement']:.2f} |" + _training_gains(p))
            lines.append("")
        if s["alpha_sweep"]:
            lines += ["Alpha sweep (Fig. 4; the paper's best: 0.7):", "",
                      "| alpha (L:G) | runs | seeds | average return [95% CI] | gain over MADDPG [95% CI] |",
                      "| --- | --- | --- | --- | --- |"]
            for a, fr in sorted(s["alpha_sweep"].items(), key=lambda kv: float(kv[0])):
                ratio = f"{round(10 * float(a))}:{10 - round(10 * float(a))}"
                p = s.get("vs_maddpg", {}).get(fr["label"])
                gain = "n/a" if p is None else f"{_pct(p['return_gain'])}{_ci(p['return_gain_ci'])}"
                lines.append(f"| {a} ({ratio}) | {fr['label']} | {fr['n']} | {fr['mean']:.2f} "
                             f"[{fr['ci_low']:.2f}, {fr['ci_high']:.2f}] | {gain} |")
            lines.append("")
        ctx = s.get("context")
        if ctx:
            lines += [f"Scenario context: heterogeneity {ctx['heterogeneity']:g}; the nearest heuristic scores "
                      f"{ctx['nearest']:.2f} on the {ctx['worlds']} evaluation worlds, {ctx['nearest_fraction']:.2f} "
                      f"of the analytic upper bound {ctx['upper_bound']:.1f} (headroom {ctx['headroom']:.2f}).", ""]
        if s.get("vs_nearest"):
            lines += ["Against the nearest heuristic on the same worlds (greedy average return; CI over seeds):", "",
                      "| algorithm | gain over nearest [95% CI] | seeds above nearest |", "| --- | --- | --- |"]
            for label, v in s["vs_nearest"].items():
                lines.append(f"| {label} | {_pct(v['return_gain'])}{_ci(v['return_gain_ci'])} | "
                             f"{v['seeds_above']}/{v['seeds']} |")
            lines.append("")
        if s.get("communication"):
            lines += ["Return against communication (federated bytes up and down, all agents, per run):", "",
                      "| algorithm | aggregation period (update rounds) | federated MB per run | average return "
                      "[95% CI] | gain over MADDPG [95% CI] | gain over F-MADDPG at the same period [95% CI] |",
                      "| --- | --- | --- | --- | --- | --- |"]
            comm = s["communication"]
            for label, c in sorted(comm["groups"].items(), key=lambda kv: (kv[1]["algo"], kv[1]["comm_bytes"])):
                p = s.get("vs_maddpg", {}).get(label)
                gain = "-" if p is None else f"{_pct(p['return_gain'])}{_ci(p['return_gain_ci'])}"
                period = ("-" if c["comm_bytes"] == 0 else "mixed" if c["aggregate_every"] is None
                          else str(c["aggregate_every"]))
                vf = c["vs_full_averaging"]
                over_f = "-" if vf is None else f"{_pct(vf['return_gain'])}{_ci(vf['return_gain_ci'])}"
                lines.append(f"| {label} | {period} | {c['comm_bytes'] / 1e6:.1f} | {_return(c['final_return'])} "
                             f"| {gain} | {over_f} |")
            lines.append("")
            if comm["unrecorded"]:
                lines += [f"Left out (not every run's results file holds its bytes): {', '.join(comm['unrecorded'])}.",
                          ""]
        learned = {lb: st for lb, st in s["algorithms"].items() if st.get("alpha_blocks")}
        for label, st in learned.items():
            ab = st["alpha_blocks"]
            lines += [f"Learned alpha_n of {label} (APFL; mean over agents and seeds, [min, max]):", "",
                      "| episode | " + " | ".join(str(e) for e in ab["episode"]) + " |",
                      "| --- |" + " --- |" * len(ab["episode"]),
                      "| alpha | " + " | ".join(f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi
                                              in zip(ab["mean"], ab["min"], ab["max"], strict=True)) + " |", ""]
    if len(report.get("study", [])) >= 2:
        bases = list(dict.fromkeys(b for row in report["study"] for b in row["vs"]))
        lines += ["## Across scenarios: the proposed algorithm's gain against heterogeneity and headroom", "",
                  "| scenario | heterogeneity | nearest / bound | headroom | " + " | ".join(f"gain over {b} [95% CI]"
                                                                                  for b in bases)
                  + " | gain over nearest [95% CI] |", "| --- " * (5 + len(bases)) + "|"]
        for row in report["study"]:
            gains = " | ".join(f"{_pct(row['vs'][b]['return_gain'])}{_ci(row['vs'][b]['return_gain_ci'])}"
                               if b in row["vs"] else "-" for b in bases)
            vn = row["vs_nearest"]
            near = "-" if vn is None else f"{_pct(vn['return_gain'])}{_ci(vn['return_gain_ci'])}"
            lines.append(f"| {row['scenario']} ({row['pf_label']}) | {row['heterogeneity']:g} | "
                         f"{row['nearest_fraction']:.2f} | {row['headroom']:.2f} | {gains} | {near} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], results: list[RunResult], out: Path, command: str = "",
                 wall_s: float | None = None) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"report.json": out / "report.json", "report.md": out / "report.md", "curves.csv": out / "curves.csv"}
    full = {**report, "command": command, "compare_wall_s": wall_s}
    paths["report.json"].write_text(json.dumps(full, indent=1, default=float))
    paths["report.md"].write_text(render_markdown(report, command, wall_s))
    with open(paths["curves.csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "label", "algo", "alpha", "seed", "episode", "mean_return", "avg_rate_bps"])
        for r in results:
            for t, (ret, rate) in enumerate(zip(r.curve, r.avg_rate_bps, strict=True)):
                w.writerow([r.cell.scenario_label, r.cell.label, r.cell.algo, r.cell.alpha, r.cell.seed, t,
                            f"{ret:.6f}", f"{rate:.1f}"])
    return paths


_CURVE_AXIS = {"greedy": "greedy return per UAV (held-out worlds)",
               "training": "training return per UAV (mean of 10 episodes)"}


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(report: dict[str, Any], out: Path) -> list[Path]:
    """Fig. 2 (curves, mean and min-max band), Fig. 3 (per-UAV return), Fig. 4 (alpha sweep)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from pfdrl_cli.errors import UsageError

        raise UsageError("figures need matplotlib: pip install 'pfdrl[plot]' (or pass --no-figures)") from None
    paths = []
    for sc_label, s in report["scenarios"].items():
        fig, ax = plt.subplots(figsize=(7, 4))
        for label, st in s["algorithms"].items():
            cb = st["curve_blocks"]
            (line,) = ax.plot(cb["episode"], cb["mean"], label=label)
            ax.fill_between(cb["episode"], cb["min"], cb["max"], alpha=0.2)
            if st["training"]:  # the training returns under a greedy headline: dashed, same colour
                tb = st["training"]["curve_blocks"]
                ax.plot(tb["episode"], tb["mean"], "--", color=line.get_color(), lw=0.8, label=f"{label} (training)")
        ax.set_xlabel("training episode")
        ax.set_ylabel(_CURVE_AXIS[s["curve"]])
        ax.set_title(f"Fig. 2: {sc_label} ({len(next(iter(s['algorithms'].values()))['seeds'])} seeds, min-max band)")
        ax.legend()
        paths.append(_save(plt, fig, out / f"fig2_curves_{sc_label}.png"))
        if s["pf_label"] and "maddpg" in s["algorithms"]:
            pf, base = s["algorithms"][s["pf_label"]], s["algorithms"]["maddpg"]
            key = "per_uav_local_return" if pf["per_uav_local_return"] and base["per_uav_local_return"] \
                else "per_uav_return"
            n = len(pf[key])
            fig, ax = plt.subplots(figsize=(6, 4))
            xs = np.arange(n)
            for off, st, name in ((-0.2, base, "maddpg"), (0.2, pf, s["pf_label"])):
                per_seed = np.array(st[key + "_per_seed"])
                err = np.abs(np.percentile(per_seed, [2.5, 97.5], axis=0) - per_seed.mean(0))
                ax.bar(xs + off, st[key], 0.4, yerr=err, capsize=3, label=name)
            ax.set_xticks(xs, [f"UAV {i}" for i in range(n)])
            ax.set_ylabel(("local" if key == "per_uav_local_return" else "team") + " return per episode (last 10%)")
            ax.set_title(f"Fig. 3: per-UAV {'local' if key == 'per_uav_local_return' else 'team'} return, {sc_label}")
            ax.legend()
            paths.append(_save(plt, fig, out / f"fig3_per_uav_{sc_label}.png"))
        sweep = {fr["label"]: float(a) for a, fr in sorted(s["alpha_sweep"].items(), key=lambda kv: float(kv[0]))}
        if sweep and "maddpg" in s["algorithms"]:
            fig, ax = plt.subplots(figsize=(7, 4))
            for lb in ["maddpg", *sweep]:
                st = s["algorithms"][lb]
                cb = st["curve_blocks"]
                name = lb if lb == "maddpg" else f"L:G {round(10 * sweep[lb])}:{10 - round(10 * sweep[lb])}"
                ax.plot(cb["episode"], cb["mean"], label=name)
            ax.set_xlabel("training episode")
            ax.set_ylabel(_CURVE_AXIS[s["curve"]])
            ax.set_title(f"Fig. 4: mixing weight alpha, {sc_label}")
            ax.legend()
            paths.append(_save(plt, fig, out / f"fig4_alpha_{sc_label}.png"))
        comm = (s.get("communication") or {}).get("groups", {})
        if sum(c["comm_bytes"] > 0 for c in comm.values()) >= 2:
            paths.append(_comm_figure(plt, sc_label, comm, out))
    study = report.get("study", [])
    for key, name in (("heterogeneity", "heterogeneity of the regions (the scenario's h)"),
                      ("headroom", "headroom: 1 - nearest / upper bound")):
        if len({row[key] for row in study}) >= 2:
            paths.append(_study_figure(plt, study, key, name, out))
    return paths


def _comm_figure(plt: Any, sc_label: str, comm: dict[str, Any], out: Path) -> Path:
    """Average return (95% CI) against a run's federated bytes, one line per algorithm over its
    aggregation periods; the algorithms that do not communicate as horizontal lines."""
    fig, ax = plt.subplots(figsize=(7, 4))
    by_algo: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for c in comm.values():
        by_algo[c["algo"]].append(c)
    for algo, rows in sorted(by_algo.items()):
        rows.sort(key=lambda c: c["comm_bytes"])
        fr = [c["final_return"] for c in rows]
        if all(c["comm_bytes"] == 0 for c in rows):
            ax.axhline(fr[0]["mean"], ls="--", color="grey", label=f"{algo} (no communication)")
            continue
        x = [c["comm_bytes"] / 1e6 for c in rows]
        y = [f["mean"] for f in fr]
        err = [[f["mean"] - f["ci_low"] for f in fr], [f["ci_high"] - f["mean"] for f in fr]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=algo)
        for xi, yi, c in zip(x, y, rows, strict=True):
            ax.annotate(f"P={c['aggregate_every'] or 'mixed'}", (xi, yi), textcoords="offset points", xytext=(4, 4),
                        fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("federated MB per run (up and down, all agents)")
    ax.set_ylabel("average return (95% CI)")
    ax.set_title(f"Return against communication, {sc_label}")
    ax.legend()
    return _save(plt, fig, out / f"fig_comm_{sc_label}.png")


def _study_figure(plt: Any, study: list[dict[str, Any]], key: str, name: str, out: Path) -> Path:
    """The proposed algorithm's return gain (95% CI) over each baseline against a scenario property:
    one line per scenario preset (its heterogeneity levels) and baseline, so only the levels of one
    world are joined; a scenario alone is a point."""
    fig, ax = plt.subplots(figsize=(7, 4))
    baselines = list(dict.fromkeys(b for row in study for b in row["vs"]))
    worlds = list(dict.fromkeys(row["base"] for row in study))
    span = max(row[key] for row in study) - min(row[key] for row in study)
    markers = "osD^v<>p"
    for i, base in enumerate(baselines):
        labelled = False  # one legend entry per baseline: each point carries its scenario's name
        for j, world in enumerate(worlds):
            rows = sorted((row for row in study if base in row["vs"] and row["base"] == world), key=lambda r: r[key])
            if not rows:
                continue
            x = np.array([row[key] for row in rows]) + (i - (len(baselines) - 1) / 2) * 0.01 * span  # side by side
            g = [row["vs"][base] for row in rows]
            y = [100 * v["return_gain"] for v in g]
            err = [[100 * (v["return_gain"] - v["return_gain_ci"][0]) for v in g],
                   [100 * (v["return_gain_ci"][1] - v["return_gain"]) for v in g]]
            ax.errorbar(x, y, yerr=err, marker=markers[j % len(markers)], capsize=3, color=f"C{i}",
                        label="_nolegend_" if labelled else f"over {base}")
            labelled = True
            for xi, yi, row in zip(x, y, rows, strict=True):
                ax.annotate(row["scenario"], (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xlabel(name)
    ax.set_ylabel("return gain, % (95% CI)")
    ax.set_title(f"{PROPOSED}'s gain against {key} (one point per scenario)")
    ax.legend()
    return _save(plt, fig, out / f"fig_study_{key}.png")
