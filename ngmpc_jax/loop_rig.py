"""``ngmpc run-loop``: a verified gain file at a fixed rate against a simulated rig, over UDP.

Two processes on 127.0.0.1. The controller process (:mod:`ngmpc_jax.loop_controller`: NumPy
and piqp, no JAX) loads and checks the gain file and answers each sample with a command. The
rig (this module, in the calling process) owns the clock, as a rig's I/O does: at each sample
instant ``t0 + k Ts`` (absolute schedule, no drift) it reads the simulated plant's position,
sends it with the reference, waits for the command until the next sample instant, applies it
for one period (zero-order hold) and steps the plant. A command that has not arrived by then
is a **deadline miss**: the previous command is held, and a late answer is discarded.

The plant is the gain file's identified linear model (``linear``, NumPy) or the physics model
of its config's ``[physics_plant]`` (``physics``, JAX on the rig's side only). The run is a
sequence of step experiments from rest (plant and controller reset before each), to each of
``experiment.distances_mm`` in turn, each ``experiment_s`` long, until ``duration_s``.

Measured (``run.json``): misses; the sampling instants' lateness and the period jitter
``|t_k - t_{k-1} - Ts|``; the round trip (sample sent -> command received); the controller's
own step time. The log (``steps.csv``) has the format of :mod:`ngmpc_jax.logs`, which
``ngmpc compare`` reads.
"""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .gainfile import GainFileError, loads
from .loop_controller import RESET, STOP, pack_sample, unpack_command

__all__ = ["PLANTS", "RunLoopResult", "LinearRig", "rig_from_document", "schedule", "run_loop", "timing_summary",
           "write_outputs", "summary_line", "MAX_DURATION_S"]

PLANTS = ("linear", "physics")
MAX_DURATION_S = 24 * 3600.0
_SPIN_S = 5e-4   # sleep until this long before a sample instant, then spin (time.sleep overshoots)


class LinearRig:
    """The identified model from rest at ``y0`` with ``u0`` applied, in deviation from that point:
    ``xp(k+1) = Ap xp(k) + Bp (u(k) - u0)``, ``y = y0 + Cp xp`` (mm), ``xp(0) = 0``. The model's
    slowest pole is not exactly 1, so only this form holds the rod still anywhere in the stroke;
    ``y0 = u0 = 0`` (the default) is the plain model from zero."""

    def __init__(self, Ap, Bp, Cp):
        self.Ap, self.Bp, self.Cp = (np.asarray(a, np.float64) for a in (Ap, Bp, Cp))
        self.reset()

    def reset(self, y0_mm: float = 0.0, u0_pwm: float = 0.0) -> None:
        self.x = np.zeros(self.Ap.shape[0])
        self.y0, self.u0 = float(y0_mm), float(u0_pwm)

    def output(self) -> float:
        return self.y0 + float(self.Cp @ self.x)

    def step(self, u: float) -> None:
        self.x = self.Ap @ self.x + self.Bp * (u - self.u0)


class PhysicsRig:
    """The physics plant of the config's ``[physics_plant]`` (nominal), one jitted step per sample."""

    def __init__(self, cfg):
        import jax

        from .physics import physics_init, physics_output, physics_step
        from .scenarios import simulated_plant

        physics = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, kind="physics"))
        pp = simulated_plant(physics)
        self._init = lambda: physics_init(pp)
        self._step = jax.jit(lambda s, u: physics_step(pp, s, u))
        self._out = jax.jit(physics_output)
        self.reset()
        self.step(0.0)   # compile before the clock starts
        self.output()
        self.reset()

    def reset(self) -> None:
        self.s = self._init()

    def output(self) -> float:
        return float(self._out(self.s))

    def step(self, u: float) -> None:
        self.s = self._step(self.s, u)


def rig_from_document(doc: dict, plant: str):
    if plant == "linear":
        p = doc["plant"]
        return LinearRig(p["Ap"], p["Bp"], p["Cp"])
    from .config import parse_config

    return PhysicsRig(parse_config(doc["config"], "gains.json config"))


def schedule(doc: dict, duration_s: float, experiment_s: float | None = None):
    """``[(name, r_mm, samples)]``: steps to each configured distance in turn until ``duration_s``."""
    Ts = doc["sample_time_s"]
    exp = doc["config"]["experiment"]
    each = float(exp["duration_s"] if experiment_s is None else experiment_s)
    total = int(round(duration_s / Ts))
    per = max(1, int(round(each / Ts)))
    plan, seen, k, i = [], {}, 0, 0
    dists = list(exp["distances_mm"])
    while k < total:
        r = float(dists[i % len(dists)])
        n = min(per, total - k)
        base = f"step_{r:g}mm"
        seen[base] = seen.get(base, 0) + 1
        plan.append((base if seen[base] == 1 else f"{base}_{seen[base]}", r, n))
        k, i = k + n, i + 1
    return plan


@dataclasses.dataclass
class RunLoopResult:
    experiments: dict        # name -> {time_s, r_mm, y_mm, u_pwm}
    timing: dict             # run.json's "timing"
    controller: dict         # what the controller process reported
    plant: str
    period_s: float
    sha256: str
    wall_s: float


def _sleep_until(clock, t: float) -> None:
    dt = t - clock()
    if dt > _SPIN_S:
        time.sleep(dt - _SPIN_S)
    while clock() < t:
        pass


def _start_controller(gains_path: str, solver: str, python: str, priority: int | None, timeout_s: float = 120.0):
    cmd = [python, "-m", "ngmpc_jax.loop_controller", str(gains_path), "--solver", solver]
    if priority is not None:
        cmd += ["--priority", str(priority)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()   # "ready PORT" once the gain file passed every check
    if not line.startswith("ready "):
        try:
            _, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            err = ""
        msg = (err.strip().splitlines() or [f"the controller process exited with {proc.returncode}"])[-1]
        raise GainFileError(msg.removeprefix("ngmpc run-loop controller: error: "))
    return proc, int(line.split()[1])


def _warm_up(sock, addr, n: int = 50) -> None:
    """Exchanges before the clock starts (not logged, no deadline): both sides' code paths warm."""
    sock.settimeout(5.0)
    for i in range(n):
        sock.sendto(pack_sample(0xFFFFFFFF - i, RESET, 0.0, 0.0), addr)
        try:
            sock.recv(64)
        except socket.timeout:
            raise GainFileError("the controller process does not answer (warm-up timed out)") from None


def set_priority(priority: int | None) -> None:
    """SCHED_FIFO at ``priority`` for this process (Linux; root or CAP_SYS_NICE), or nothing for None."""
    if priority is None:
        return
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        raise GainFileError(f"--priority {priority}: SCHED_FIFO refused ({getattr(exc, 'strerror', None) or exc}; "
                            "run without --priority, or as a user allowed real-time scheduling)") from None


def run_loop(gains_path, *, plant: str = "linear", duration_s: float = 60.0, experiment_s: float | None = None,
             solver: str = "piqp", priority: int | None = None, python: str = sys.executable,
             log=None) -> RunLoopResult:
    """Run the loop (module docstring); ``log(msg)`` is told of progress every 10 s. ``priority``:
    SCHED_FIFO priority of both processes (None: normal scheduling)."""
    set_priority(priority)
    proc, port = _start_controller(gains_path, solver, python, priority)   # it checks the file first
    try:
        doc = loads(Path(gains_path).read_text(encoding="utf-8"), str(gains_path))
        Ts = float(doc["sample_time_s"])
        plan = schedule(doc, duration_s, experiment_s)
        rig = rig_from_document(doc, plant)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    addr = ("127.0.0.1", port)
    n = sum(p[2] for p in plan)
    t_tx, t_rx, t_plan = np.zeros(n), np.full(n, np.nan), np.zeros(n)
    compute, status, its = np.full(n, np.nan), np.zeros(n, np.int64), np.zeros(n, np.int64)
    experiments = {}
    clock = time.perf_counter
    t_start = clock()
    try:
        _warm_up(sock, addr)
        t0 = clock() + 0.05
        k = 0
        next_log = 10.0
        for name, r, m in plan:
            rig.reset()
            u_hold = 0.0
            ys, us = np.zeros(m), np.zeros(m)
            for i in range(m):
                t_plan[k] = t_s = t0 + k * Ts
                _sleep_until(clock, t_s)
                t_tx[k] = clock()
                y = rig.output()
                sock.sendto(pack_sample(k, RESET if i == 0 else 0, y, r), addr)
                got = None
                while got is None:
                    left = t_s + Ts - clock()
                    if left <= 0:
                        break
                    sock.settimeout(left)
                    try:
                        pkt = unpack_command(sock.recv(64))
                    except (socket.timeout, BlockingIOError):
                        break
                    if pkt is not None and pkt[0] == k:
                        got = pkt
                if got is not None:
                    t_rx[k] = clock()
                    _, status[k], its[k], u, compute[k] = got
                else:
                    u = u_hold
                ys[i], us[i] = y, u
                rig.step(u)
                u_hold = u
                k += 1
                if log is not None and k * Ts >= next_log:
                    log(f"{k * Ts:.0f} s of {n * Ts:.0f} s, {int(np.sum(np.isnan(t_rx[:k])))} deadline misses")
                    next_log += 10.0
            experiments[name] = {"time_s": np.arange(m) * Ts, "r_mm": np.full(m, r), "y_mm": ys, "u_pwm": us}
        sock.sendto(pack_sample(k, STOP, 0.0, 0.0), addr)
        out, err = proc.communicate(timeout=30)
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    try:
        info = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        info = {"error": (err.strip().splitlines() or ["no report"])[-1]}
    timing = timing_summary(Ts, t_plan, t_tx, t_rx, compute, its)
    timing["priority"] = priority
    return RunLoopResult(experiments, timing, info, plant, Ts, doc.get("sha256", ""), clock() - t_start)


def _pct(x, scale=1e6) -> dict:
    """p50, p99 and max of ``x`` (seconds) in microseconds."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(x, [50, 99])
    return {"p50": round(float(p50) * scale, 3), "p99": round(float(p99) * scale, 3),
            "max": round(float(np.max(x)) * scale, 3)}


def timing_summary(Ts, t_plan, t_tx, t_rx, compute, its) -> dict:
    missed = np.isnan(t_rx)
    n = int(t_tx.size)
    period = np.diff(t_tx)
    return {"samples": n, "period_s": Ts, "deadline_misses": int(missed.sum()),
            "miss_rate": float(missed.mean()) if n else 0.0,
            "first_misses": [int(i) for i in np.nonzero(missed)[0][:20]],
            "period_jitter_us": _pct(np.abs(period - Ts)), "sample_lateness_us": _pct(t_tx - t_plan),
            "round_trip_us": _pct(t_rx - t_tx), "controller_step_us": _pct(compute),
            "mean_period_s": float(np.mean(period)) if n > 1 else Ts,
            "max_qp_iterations": int(its.max(initial=0))}


def write_outputs(folder, res: RunLoopResult) -> None:
    """``steps.csv`` (the log :func:`ngmpc_jax.logs.read_steps_csv` reads) and ``run.json``."""
    from .io import write_json
    from .logs import write_steps_csv

    folder = Path(folder)
    write_steps_csv(folder / "steps.csv", res.experiments)
    write_json(folder / "run.json", {"plant": res.plant, "gains_sha256": res.sha256, "timing": res.timing,
                                     "controller": res.controller, "wall_s": round(res.wall_s, 3),
                                     "experiments": {k: int(v["time_s"].size) for k, v in res.experiments.items()},
                                     "protocol": "docs/deploy.md (UDP on 127.0.0.1, 32-byte packets)"})


def summary_line(res: RunLoopResult, out_dir: str) -> str:
    t = res.timing
    j, rt = t["period_jitter_us"], t["round_trip_us"]
    fmt = lambda d: "n/a" if d["p50"] is None else f"p50 {d['p50']:.0f} / p99 {d['p99']:.0f} / max {d['max']:.0f} us"  # noqa: E731
    jax_note = "" if res.controller.get("jax_imported") is False else "; WARNING: the controller process imported JAX"
    return (f"{t['samples']} samples at {1e3 * res.period_s:g} ms ({t['samples'] * res.period_s:g} s, {res.plant} plant): "
            f"{t['deadline_misses']} deadline misses ({100 * t['miss_rate']:.2f} %); period jitter {fmt(j)}; round trip "
            f"{fmt(rt)}; max QP iterations {t['max_qp_iterations']}{jax_note}. Wrote {out_dir}/steps.csv, run.json")
