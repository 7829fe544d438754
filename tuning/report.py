"""Files of ``ngmpc tune``: tuned.toml, history.csv, report.md, and the stdout summary."""

from __future__ import annotations

import csv
import io
import time

import numpy as np

from ngmpc_jax.config import config_like_source
from ngmpc_jax.metrics import METRIC_NAMES

from .tune import TuneOutcome

__all__ = ["tuned_toml", "history_csv", "report_md", "summary_line", "losses_matrix", "write_tune_outputs",
           "tune_summary"]


def _kept(out: TuneOutcome) -> dict:
    """The row of the kept search among ``out.batches``."""
    return next(r for r in out.batches if r["kept"])


def tuned_toml(out: TuneOutcome, source: str, version: str) -> str:
    """A complete config (every command accepts it) with the tuned gains, and a provenance header: the
    source file's text with the tuned values edited in (its comments kept), or a compact dump."""
    c = out.certification
    head = [
        f"# Tuned by ngmpc-jax {version} from {source} on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        f"# Robust objective {out.objective_start['loss']:.6g} (start) -> {out.objective_tuned['loss']:.6g} (tuned);"
        f" certified: {c['certified']} (spectral radius {c['spectral_radius']:.4f} <= {c['spectral_radius_limit']:.4f},"
        f" (1 + {c['knl_margin']:g}) k_nl(e_max) = {(1 + c['knl_margin']) * c['k_nl_at_e_max']:.4f}"
        f" < bound {c['knl_stability_bound']:.4f}).",
    ]
    if out.batches:
        kept = _kept(out)
        head.append(f"# Kept: the search on the batch of tuning.seed = {kept['seed']}, of tuning.batches = "
                    f"{len(out.batches)} (seeds {out.batches[0]['seed']}-{out.batches[-1]['seed']}); the objective "
                    "above is on that batch (report.md, Searches).")
    if out.fell_back:
        head.append("# No certified iterate was found: these are the start gains, unchanged.")
    return config_like_source(out.tuned_config, "\n".join(head))


def losses_matrix(out: TuneOutcome) -> np.ndarray:
    return np.stack([h["loss"] for h in out.result.history])


def history_csv(out: TuneOutcome) -> str:
    """``step, loss, <one column per tuned number>`` for the restart that won, then per-restart losses."""
    res = out.result
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    R = res.best_loss.size
    w.writerow(["step", "loss", *out.names, "certified", "spectral_radius", *[f"loss_restart_{i}" for i in range(R)]])
    i = res.restart if res.restart >= 0 else int(np.argmin(res.best_loss))  # -1: the population's best won
    for h, row in zip(res.history, out.param_history[:, i]):
        rho = "" if h["aux"] is None else repr(float(h["aux"].rho[i]))
        w.writerow([h["step"], repr(float(h["loss"][i])), *[repr(float(x)) for x in row],
                    int(h["ok"][i]), rho, *[repr(float(x)) for x in h["loss"]]])
    return buf.getvalue()


def population_csv(pop) -> str:
    """``generation, evaluations, time_s, best_loss, generation_best_loss, sigma`` of the population search."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["generation", "evaluations", "time_s", "best_loss", "generation_best_loss", "sigma"])
    for h in pop.history:
        w.writerow([h["generation"], h["evals"], f"{h['time_s']:.3f}", repr(h["best_loss"]), repr(h["gen_best_loss"]),
                    repr(h["sigma"])])
    return buf.getvalue()


TERM_MEANING = {
    "loss": "the objective: performance + noise + penalty",
    "performance": "the smooth tracking and overshoot terms over the batch (tuning.weights)",
    "noise": "the valve-chatter term: weight times the std of u under measurement noise",
    "penalty": "the stability penalty: grows when rho or rho_knl exceeds 1 - tuning.spectral_radius_margin",
    "rho": "spectral radius of the nominal linear loop at k_nl = 1 (certified: <= 1 - margin)",
    "rho_knl": "spectral radius at the constant k_nl = (1 + knl_margin) k_nl(e_max) (certified: <= 1 - margin)",
    "noise_u_std_pwm": "std of u under the measurement noise, PWM counts",
}


def _reasons(failures: dict) -> str:
    got = [f"{k} {v}" for k, v in failures.items() if v]
    return ", ".join(got) if got else "none"


def _fmt(v, spec=".3f"):
    return "never" if v is None else format(v, spec)


def _params_table(out: TuneOutcome) -> list[str]:
    rows = ["| parameter | start | tuned |", "|---|---|---|"]
    for name in ("k", "e_max", "R", "alpha", "poles", "deadband_mm", "u_comp_pwm"):
        if name not in ("k", "e_max", "R", "alpha", "poles") and name not in out.tuned_config.tuning.tuned:
            continue
        a, b = (np.asarray(getattr(p, name), np.float64) for p in (out.start, out.tuned))
        show = (lambda x: ", ".join(f"{v:.5g}" for v in np.atleast_1d(x)))  # noqa: E731
        rows.append(f"| {name} | {show(a)} | {show(b)} |")
    return rows


def report_md(out: TuneOutcome, cfg_source: str) -> str:
    c0, c1 = out.certification_start, out.certification
    o0, o1 = out.objective_start, out.objective_tuned
    t = out.timing
    L = [f"# Tuning report: {cfg_source}", ""]
    L += [_method_line(out) + (" **No certified iterate was found; the start gains are kept.**" if out.fell_back
                               else ""), ""]
    if out.batches:
        L += _batches_md(out) + [""]
    L += ["## Parameters", ""] + _params_table(out) + [""]
    L += ["## Objective on the training batch", "",
          "| term | start | tuned | meaning |", "|---|---|---|---|"]
    for k in ("loss", "performance", "noise", "penalty", "rho", "rho_knl", "noise_u_std_pwm"):
        L.append(f"| {k} | {o0[k]:.6g} | {o1[k]:.6g} | {TERM_MEANING[k]} |")
    L += ["", "## Nominal plant: exact metrics", "",
          "| distance [mm] | | rise [s] | settling [s] | overshoot [%] | e_ss [mm] | max abs u [PWM] |",
          "|---|---|---|---|---|---|---|"]
    if out.before is not None:
        for rb, ra in zip(out.before["nominal"], out.after["nominal"]):
            for tag, r in (("start", rb), ("tuned", ra)):
                L.append(f"| {r['distance_mm']:g} | {tag} | {_fmt(r['rise_time_s'])} | {_fmt(r['settling_time_s'])} | "
                         f"{r['overshoot_pct']:.3f} | {r['steady_state_error_mm']:.2e} | {r['max_abs_u_pwm']:.1f} |")
        mb, ma = out.before["montecarlo"], out.after["montecarlo"]
        L += ["", f"## Held-out Monte Carlo: {mb['n_scenarios']} perturbed plants (seed {mb['seed']}, never seen by "
              "the tuner) x every distance, real quantisers", "",
              f"Failure rate: start {100 * mb['failure_rate']:.2f} %, tuned {100 * ma['failure_rate']:.2f} % "
              f"(start: {_reasons(mb['failures'])}; tuned: {_reasons(ma['failures'])}; a plant can fail for several "
              "reasons).", "", _hunting_line(out.tuned_config, mb, ma), "",
              "Percentiles over every (plant, distance) pair, pooled over the distances (per distance: "
              "`summary.json`, `holdout.*.metrics_by_distance`).", "",
              "| metric | | p5 | p50 | p95 | max |", "|---|---|---|---|---|---|"]
        for name in METRIC_NAMES:
            for tag, m in (("start", mb), ("tuned", ma)):
                s = m["metrics"][name]
                L.append(f"| {name} | {tag} | {_fmt(s['p5'], '.4g')} | {_fmt(s['p50'], '.4g')} | "
                         f"{_fmt(s['p95'], '.4g')} | {_fmt(s['max'], '.4g')} |")
    if out.generalisation is not None:
        from .generalisation import generalisation_md

        L += [""] + generalisation_md(out.generalisation)
    L += ["", "## Certification (NumPy float64, nominal model)", "",
          "| check | start | tuned | limit |", "|---|---|---|---|",
          f"| spectral radius at k_nl = 1 | {c0['spectral_radius']:.5f} | {c1['spectral_radius']:.5f} | <= {c1['spectral_radius_limit']:.5f} |",
          f"| k_nl(e_max) | {c0['k_nl_at_e_max']:.4f} | {c1['k_nl_at_e_max']:.4f} | |",
          f"| k_nl stability bound | {c0['knl_stability_bound']:.4f} | {c1['knl_stability_bound']:.4f} | |",
          f"| (1 + {c1['knl_margin']:g}) k_nl(e_max) < bound | {c0['k_nl_ok']} | {c1['k_nl_ok']} | |",
          f"| **certified** | {c0['certified']} | **{c1['certified']}** | |", "",
          "## Time", "",
          f"setup {t['setup_s']:.1f} s, compile {t['compile_s']:.1f} s, optimise {t['optimise_s']:.1f} s, "
          f"certify {t['certify_s']:.1f} s, held-out Monte Carlo {t['holdout_s']:.1f} s"
          + (f", {t['batches']} searches, validation Monte Carlo {t['validation_s']:.1f} s" if out.batches else "")
          + f"; total {t['total_s']:.1f} s on {t['devices']} device(s).", ""]
    return "\n".join(L)


def _batches_md(out: TuneOutcome) -> list[str]:
    """The ``tuning.batches`` searches and the validation Monte Carlo that chose among them."""
    cfg = out.tuned_config
    t = cfg.tuning
    fr = ""
    if cfg.plant.kind == "physics":
        fr = {"lugre": "LuGre friction, ", "exact": "exact stick/slip friction, "}[t.batch_friction]
    kept = _kept(out)
    L = ["## Searches", "",
         f"{len(out.batches)} searches (`tuning.batches`), each on its own batch of {t.n_plants} perturbed plants and "
         f"with its own search seed. Each one's gains ran on a validation Monte Carlo of {t.validation_n} other plants "
         f"(seed {t.validation_seed}, {fr}real quantisers, every distance); the gains that fail on the fewest are kept "
         f"(ties: the lower settling p95): the batch of `tuning.seed = {kept['seed']}`. Training objectives of "
         "different batches are not comparable; a search that found no certified gains (it returns the start's) "
         "comes last. The held-out Monte Carlo below runs yet other plants "
         f"(seed {t.holdout_seed}), which the choice never saw.", "",
         "| batch seed | training objective | validation failures | of which hunting | validation settling p95 [s] | kept |",
         "|---|---|---|---|---|---|"]
    for r in out.batches:
        ts = r["validation_settling_p95_s"]
        obj = "none certified: the start's gains" if r["fell_back"] else f"{r['objective']:.6g}"
        L.append(f"| {r['seed']} | {obj} | "
                 f"{100 * r['validation_failure_rate']:.2f} % | {r['validation_failures'].get('hunting', 0)} | "
                 f"{_fmt(ts)} | {'**yes**' if r['kept'] else ''} |")
    return L


def _method_line(out: TuneOutcome) -> str:
    t, res, pop = out.timing, out.result, out.population
    from .tune import optimiser_settings
    from .tuner import early_stop_text

    stop = early_stop_text(t["steps_run"], optimiser_settings(out.tuned_config)) if res.stopped_early else "all steps"
    grad = (f"gradient tuner: {t['steps_run']} steps ({stop}), "
            f"{res.best_loss.size} restarts, {t['gradient_mode']}-mode gradients")
    if t.get("method", "gradient") == "gradient":
        return (f"Method `gradient`: {grad}; the best certified iterate came from restart {res.restart} at step "
                f"{res.step}.")
    lam0 = pop.history[0]["lam"] if pop.history else 0
    if pop.blocks:
        runs = (f", one search per distance group ({pop.blocks}, sampled together), {pop.restarts} restart(s) of a "
                f"group's search after it converged")
    elif pop.restarts:
        runs = (f", {pop.restarts} IPOP restart(s) after convergence (up to {max(h['lam'] for h in pop.history)} "
                f"candidates, evaluated in pieces of {lam0})")
    else:
        runs = ""
    each = f"piece of {lam0}" if pop.restarts else "generation"
    popl = (f"population search: CMA-ES, {pop.generations} generations of {lam0} candidates{runs}, each {each} one "
            f"batched rollout ({pop.evaluations} evaluations in {pop.wall_s:.1f} s, best certified objective "
            f"{pop.loss:.6g})")
    if t["method"] == "population":
        return f"Method `population`: {popl}."
    won = "the population's best (the refinement did not improve on it)" if res.restart < 0 else (
        f"restart {res.restart} of the refinement at step {res.step}")
    return f"Method `hybrid`: {popl}; then the {grad} from its best distinct candidates. The winner: {won}."


def summary_line(out: TuneOutcome, out_dir: str) -> str:
    o0, o1 = out.objective_start["loss"], out.objective_tuned["loss"]
    t = out.timing
    how = (f"{t['steps_run']} steps" if out.population is None else
           f"{out.population.generations} generations" + (f" + {t['steps_run']} steps" if t["method"] == "hybrid" else ""))
    if out.batches:
        kept = _kept(out)
        how += (f", best of {len(out.batches)} batches on {out.tuned_config.tuning.validation_n} validation plants: "
                f"seed {kept['seed']}")
    s = (f"Tuned {', '.join(out.names)} ({t.get('method', 'gradient')}: {how}, {t['total_s']:.0f} s): robust "
         f"objective {o0:.4g} -> {o1:.4g} ({100 * (o1 - o0) / o0:+.1f} %); ")
    if out.before is not None:
        mb, ma = out.before["montecarlo"], out.after["montecarlo"]
        sb, sa = mb["metrics"]["settling_time_s"], ma["metrics"]["settling_time_s"]
        s += (f"held-out settling p50 {_fmt(sb['p50'])} -> {_fmt(sa['p50'])} s, p95 {_fmt(sb['p95'])} -> "
              f"{_fmt(sa['p95'])} s, failure rate {100 * mb['failure_rate']:.2f} -> {100 * ma['failure_rate']:.2f} %; ")
    c = out.certification
    s += (f"{'certified' if c['certified'] else 'NOT certified'} (spectral radius {c['spectral_radius']:.3f}, "
          f"k_nl(e_max) {c['k_nl_at_e_max']:.3f} vs bound {c['knl_stability_bound']:.2f}). Wrote {out_dir}/")
    return s


def tune_summary(out: TuneOutcome) -> dict:
    """JSON-ready: parameters, objective terms, certification, timing and held-out summaries."""
    f = lambda p: {k: np.asarray(v, np.float64).tolist() for k, v in p._asdict().items()}  # noqa: E731
    d = {"start": f(out.start), "tuned": f(out.tuned), "objective_start": out.objective_start,
         "objective_tuned": out.objective_tuned, "certification_start": out.certification_start,
         "certification": out.certification, "timing": out.timing, "fell_back": out.fell_back}
    if out.before is not None:
        d["holdout"] = {"start": out.before["montecarlo"], "tuned": out.after["montecarlo"]}
    if out.batches:
        d["batches"] = out.batches
    if out.generalisation is not None:
        g = out.generalisation
        d["generalisation"] = {"n": g["n"], "seed": g["seed"], "ood_seed": g["ood_seed"], "ood_factor": g["ood_factor"],
                               "widened": g["widened"], "verdict": g["verdict"],
                               "held_out": {k: {"failure_rate": v["failure_rate"], "metrics": v["metrics"]}
                                            for k, v in g["held_out"].items()},
                               "ood": {k: {"failure_rate": v["failure_rate"], "metrics": v["metrics"]}
                                       for k, v in g["ood"].items()}}
    return d


def _hunting_line(cfg, mb: dict, ma: dict) -> str:
    """Whether the gains hunt: a limit cycle of more than ``montecarlo.hunting_limit_mm`` peak to peak."""
    n = mb["n_scenarios"]
    hb, ha = mb["failures"].get("hunting", 0), ma["failures"].get("hunting", 0)
    lim = cfg.montecarlo.hunting_limit_mm
    pb, pa = mb["metrics"]["peak_to_peak_mm"]["p50"], ma["metrics"]["peak_to_peak_mm"]["p50"]
    verdict = "The tuned gains **hunt**" if ha else "The tuned gains do not hunt"
    line = (f"{verdict}: a limit cycle (peak to peak over the last second above {lim:g} mm) on {ha} of {n} held-out "
            f"plants (start: {hb} of {n}); median peak to peak {_fmt(pb)} mm at the start, {_fmt(pa)} mm tuned.")
    if cfg.plant.kind == "physics":
        held = {"lugre": "LuGre friction (bristles that hold the rod)", "exact": "exact stick/slip friction",
                "smooth": "smooth (tanh) friction, which cannot stick"}[cfg.physics_plant.friction]
        batch = {"lugre": "LuGre friction (smooth, and its bristles hold the rod)",
                 "exact": "exact stick/slip friction"}[cfg.tuning.batch_friction]
        line += (f" The plant is the physics model: the tuner's batch ran {batch}, and this Monte Carlo runs the "
                 f"config's {held}.")
    return line


def write_tune_outputs(folder, out: TuneOutcome, cfg, version: str) -> None:
    """tuned.toml, history.csv, report.md, summary.json, loss.png, step_responses.png into ``folder``."""
    from pathlib import Path

    from ngmpc_jax.io import write_json
    from ngmpc_jax.plotting import plot_before_after, plot_loss

    folder = Path(folder)
    name = Path(cfg.source).name
    (folder / "tuned.toml").write_text(tuned_toml(out, cfg.source, version))
    (folder / "history.csv").write_text(history_csv(out))
    if out.population is not None:
        (folder / "population.csv").write_text(population_csv(out.population))
    (folder / "report.md").write_text(report_md(out, cfg.source))
    write_json(folder / "summary.json", tune_summary(out))
    plot_loss(folder / "loss.png", losses_matrix(out), out.result.restart, f"tuning objective ({name})")
    if out.before is not None:
        plot_before_after(folder / "step_responses.png", cfg.plant.Ts, out.before["nominal"], out.after["nominal"],
                          out.before["envelope"], out.after["envelope"],
                          f"NG-CMPC before (dashed) and after (solid) tuning ({name})")
