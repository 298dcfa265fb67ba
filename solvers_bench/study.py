"""``python -m solvers_bench study constrained-vs-unconstrained``: what the limits cost and what they save.

The same problems are run with the unconstrained "qr" baseline and with constrained backends,
with and without the 0.25 kg payload (the nominal part), and over random payloads, noise seeds
and model errors (``mass_scale``; the Monte-Carlo part). Two more parts answer "what estimation
buys" (each controller with the disturbance estimator off and on, under the unknown payload and
under measurement noise: the after-motion offset and the torque chatter) and "what the time law
costs" (the path-parameter law against the limit-aware one of ``[reference]``). Studies do not measure time, so the runs
go in parallel: a process pool (two workers) by default, or a Dask cluster with ``--scheduler``.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench import UserError
from solvers_bench.grid import bench_problem, problem_name, truncate
from solvers_bench.markdown_html import to_html
from solvers_bench.results import Table, atomic_save_npz, atomic_write_text, read_rows, write_machine

STUDY_CSV = "study.csv"
NEAR = 0.98
KEY = ("case",)
FIELDS = ("case", "part", "problem", "controller", "payload", "mass_scale", "seed", "noise_q", "status", "error",
          "steps", "cartesian_rms_mm", "cartesian_max_mm", "joint_rms_rad", "tau_limit_excess", "qd_limit_excess",
          "q_limit_excess", "max_abs_tau", "energy_tau2_Ts", "near_tau", "near_qd", "fallbacks",
          "inaccurate", "estimator", "time_law", "after_motion_mm", "chatter_Nm", "path_deviation_max_mm",
          "planned_duration_s", "task", "task_clearance_mm", "end_error_mm")
NOISE_Q = 1e-4
"""Measurement noise of the noise cases (rad; 10x that in rad/s on the speeds)."""
TASK_PROBLEMS = ("paper_box", "ur5_shelf")
"""The shipped problems with task-space constraints: the study's task-space part runs each with and without them."""
TASK_CLEARANCE_MM = -1.0
"""The clearance (mm) a run with hard task-space constraints must keep (issue #27): at least this."""


def make_cases(problems: list[str], constrained: list[str], mc_samples: int, max_steps: int | None) -> list[dict]:
    """The study's runs: nominal (payload 0 and 0.25) and Monte-Carlo samples, each with every controller."""
    cases = []
    rng = np.random.default_rng(2024)
    for prob in problems:
        for ctrl in ["qr", *constrained]:
            for payload in (0.0, 0.25):
                cases.append({"case": f"nominal__{problem_name(prob)}__{ctrl}__p{payload:g}", "part": "nominal",
                              "problem": prob, "controller": ctrl, "payload": payload, "mass_scale": 1.0, "seed": 0,
                              "noise_q": 0.0, "max_steps": max_steps})
        for i in range(mc_samples):
            payload, mass, seed = float(rng.uniform(0.0, 0.25)), float(rng.uniform(0.9, 1.1)), i + 1
            for ctrl in ["qr", *constrained]:
                cases.append({"case": f"mc__{problem_name(prob)}__{ctrl}__s{i}", "part": "monte-carlo",
                              "problem": prob, "controller": ctrl, "payload": round(payload, 4),
                              "mass_scale": round(mass, 4), "seed": seed, "noise_q": NOISE_Q, "max_steps": max_steps})
        for ctrl in ["qr", *constrained]:
            for est in ("off", "input"):  # what estimation buys: the unknown payload, then noise
                for what, payload, noise in (("payload", 0.25, 0.0), ("noise", 0.0, NOISE_Q)):
                    cases.append({"case": f"est__{problem_name(prob)}__{ctrl}__{what}__{est}", "part": "estimation",
                                  "problem": prob, "controller": ctrl, "payload": payload, "mass_scale": 1.0,
                                  "seed": 1, "noise_q": noise, "estimator": est, "max_steps": max_steps})
            for law in ("path", "limits"):  # what the time law costs
                cases.append({"case": f"law__{problem_name(prob)}__{ctrl}__{law}", "part": "time law",
                              "problem": prob, "controller": ctrl, "payload": 0.0, "mass_scale": 1.0, "seed": 0,
                              "noise_q": 0.0, "time_law": law, "max_steps": max_steps})
    return cases


def make_task_cases(problems: list[str], constrained: list[str], max_steps: int | None) -> list[dict]:
    """The task-space part: each problem with its task-space constraints and without them, every controller.

    These run from their own problem files (their own time law: the constraints, not the limits, are
    what this part is about), whole: ``max_steps`` (the other parts' truncation) would stop them
    before the constraints bind, so it is not applied here.
    """
    del max_steps
    return [{"case": f"task__{problem_name(prob)}__{ctrl}__{task}", "part": "task space", "problem": prob,
             "controller": ctrl, "payload": 0.0, "mass_scale": 1.0, "seed": 0, "noise_q": 0.0, "task": task,
             "own_file": True, "max_steps": None}
            for prob in problems for ctrl in ["qr", *constrained] for task in ("with", "without")]


def run_case(case: dict) -> dict[str, Any]:
    """Run one study case (in a worker); returns the CSV row and, for nominal cases, trajectories."""
    import dataclasses

    from mpcarm.simulation import simulate

    row = {k: case[k] for k in FIELDS if k in case}
    try:
        # the path-parameter time law (grid.BENCH_TIME_LAW), under which the fast move's limits bind;
        # (the two laws compared in the closed loop: solvers_bench.reference_timing)
        if case.get("own_file"):
            from mpcarm.problem import load_problem
            from solvers_bench.grid import problem_path

            p = load_problem(problem_path(case["problem"]))
        else:
            p = bench_problem(case["problem"])
        task = p.limits.task  # the file's constraints: the run without them is measured against them too
        if case.get("task") == "without":
            p = dataclasses.replace(p, limits=dataclasses.replace(p.limits, task=()))
        p = dataclasses.replace(p, simulation=dataclasses.replace(
            p.simulation, payload=case["payload"], mass_scale=case["mass_scale"], seed=case["seed"],
            noise_q=case["noise_q"], noise_qd=10 * case["noise_q"]))
        if case.get("estimator") == "off":  # the paper's controller: the raw measurement
            p = dataclasses.replace(p, estimator=None)
        elif case.get("estimator") and p.estimator is not None and case["noise_q"]:  # the filter knows the noise
            p = dataclasses.replace(p, estimator=dataclasses.replace(
                p.estimator, disturbance=case["estimator"], noise_q=case["noise_q"], noise_qd=10 * case["noise_q"]))
        if case.get("time_law"):
            p = dataclasses.replace(p, reference=dataclasses.replace(p.reference, time_law=case["time_law"]))
        ref = p.make_reference()
        r = simulate(p, solver=case["controller"], reference=truncate(ref, case.get("max_steps")))
    except Exception as exc:  # noqa: BLE001 - reported as a row
        return {"row": row | {"problem": problem_name(case["problem"]), "status": "error",
                              "error": f"{type(exc).__name__}: {exc}"[:300]}}
    s = r.summary()
    lim = r.limits
    end_motion = r.reference.t[-1] - p.hold_end
    after = r.cartesian_error()[r.t >= end_motion + 0.3]
    row |= {"estimator": "off" if p.estimator is None else p.estimator.disturbance, "time_law": s["time_law"],
            "after_motion_mm": float(np.max(after) * 1e3) if len(after) else float("nan"),
            "chatter_Nm": float(np.sqrt(np.mean(np.sum(np.diff(r.tau_applied, axis=0) ** 2, axis=1)))),
            "path_deviation_max_mm": s["path_deviation_max_mm"], "planned_duration_s": s["planned_duration_s"],
            "end_error_mm": s["end_error_mm"]}
    if case.get("task"):  # the clearance of the file's constraints, also in the run without them
        from mpcarm.control.task_space import clearances

        row |= {"task": case["task"],
                "task_clearance_mm": float(np.min(clearances(p.controller_model(), task, r.q)) * 1e3)}
    row |= {"problem": p.name, "status": "ok", "error": "", "steps": s["steps"],
            **{k: s[k] for k in ("cartesian_rms_mm", "cartesian_max_mm", "joint_rms_rad", "tau_limit_excess",
                                 "qd_limit_excess", "q_limit_excess", "max_abs_tau", "energy_tau2_Ts", "fallbacks",
                                 "inaccurate")},
            "near_tau": np.mean(np.abs(r.tau_planned) >= NEAR * lim.tau_max, axis=0).tolist(),
            "near_qd": np.mean(np.abs(r.qd) >= NEAR * lim.qd_max, axis=0).tolist()}
    out: dict[str, Any] = {"row": row}
    if case["part"] == "nominal":
        out["traj"] = {"t": r.t, "qd": r.qd, "tau": r.tau_planned, "tau_applied": r.tau_applied,
                       "tau_max": lim.tau_max, "qd_max": lim.qd_max, "err_mm": r.cartesian_error() * 1e3}
    return out


def _has_task(problem: str) -> bool:
    """Whether a problem file has task-space constraints."""
    from mpcarm.problem import load_problem
    from solvers_bench.grid import problem_path

    return bool(load_problem(problem_path(problem)).limits.task)


def run_study(out: Path, cases: list[dict], scheduler: str | None = None, workers: int = 2,
              progress: bool = True) -> tuple[int, int]:
    """Run the cases not yet in ``study.csv``, in parallel; rows are appended as they finish."""
    from tqdm import tqdm

    client = None
    if scheduler:  # connect first: an unreachable scheduler is one line, before any output
        from distributed import Client, as_completed

        try:
            client = Client(scheduler)
        except (OSError, TimeoutError, ValueError) as exc:  # unreachable, refused, or not an address
            raise UserError(f"cannot connect to the Dask scheduler at {scheduler!r}: {type(exc).__name__}: {exc}"
                            ) from None
    table = Table(out / STUDY_CSV, FIELDS, KEY)
    todo = [c for c in cases if not table.done([c["case"]])]
    bar = tqdm(total=len(todo), desc="study", unit="run", disable=not progress)

    def done(res: dict) -> None:
        if "traj" in res:
            atomic_save_npz(out / "traj" / f"{res['row']['case']}.npz", **res["traj"])
        table.append(res["row"])
        bar.update()

    if client is not None:
        with client:
            futures = client.map(run_case, todo, pure=False)
            for fut in as_completed(futures):
                done(fut.result())
    else:
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures import as_completed as cf_completed

        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(run_case, c) for c in todo]
            for fut in cf_completed(futs):
                done(fut.result())
    bar.close()
    return len(todo), len(cases) - len(todo)


def _j(r: dict[str, str], k: str) -> list[float]:
    return json.loads(r[k]) if r.get(k) else []


def _overlay(out: Path, prob: str, payload: str, ctrls: list[str]) -> str | None:
    from matplotlib.figure import Figure

    trajs = {c: out / "traj" / f"nominal__{prob}__{c}__p{payload}.npz" for c in ctrls}
    trajs = {c: f for c, f in trajs.items() if f.exists()}
    if len(trajs) < 2:
        return None
    with np.load(next(iter(trajs.values()))) as d:
        nj = d["qd"].shape[1]
    fig = Figure(figsize=(14, 5.5), dpi=90, layout="constrained")
    axs = fig.subplots(2, nj, sharex=True)
    for i, (c, f) in enumerate(trajs.items()):
        with np.load(f) as d:
            t = d["t"]
            for j in range(nj):
                axs[0, j].plot(t, d["qd"][:, j], color=f"C{i}", lw=1, label=c)
                axs[1, j].plot(t[:-1], d["tau"][:, j], color=f"C{i}", lw=1, label=c)
                if i == 0:
                    for a, lim in ((axs[0, j], d["qd_max"][j]), (axs[1, j], d["tau_max"][j])):
                        a.axhline(lim, color="k", ls=":", lw=0.8)
                        a.axhline(-lim, color="k", ls=":", lw=0.8)
    for j in range(nj):
        axs[0, j].set_title(f"joint {j + 1}")
        axs[1, j].set_xlabel("t (s)")
    axs[0, 0].set_ylabel("qd (rad/s)")
    axs[1, 0].set_ylabel("planned tau (N m)")
    axs[0, 0].legend(fontsize=7)
    fig.suptitle(f"{prob}, payload {payload} kg: joint speeds and torques against their limits (dotted)")
    name = f"overlay_{prob}_p{payload}.png"
    fig.savefig(out / name)
    return name


def write_study_report(out: Path) -> Path:
    """Write study.md, study.html and the overlay PNGs."""
    rows = [r for r in read_rows(out / STUDY_CSV) if r["status"] == "ok"]
    nom = [r for r in rows if r["part"] == "nominal"]
    mc = [r for r in rows if r["part"] == "monte-carlo"]
    machine = json.loads((out / "machine.json").read_text()) if (out / "machine.json").exists() else {}
    fmt = lambda v: ", ".join(f"{x:.3g}" for x in v)  # noqa: E731
    md = ["# Constrained against unconstrained MPC", "",
          f"Command `{machine.get('command', 'python -m solvers_bench study constrained-vs-unconstrained')}`, "
          f"date {machine.get('date', '?')}. The unconstrained baseline is `qr` (square-root least squares, "
          "no limits; the actuators saturate the torque it asks for); the constrained controllers solve the QP "
          "with the torque, speed and position limits of each problem. Limit excess is the largest "
          "`|x| - limit` over the run (negative: the limit was never reached); `near` is the fraction of steps "
          f"with `|tau| >= {NEAR} tau_max` (planned torque) or `|qd| >= {NEAR} qd_max`, per joint; energy is "
          "`sum tau_applied^2 Ts`.", "",
          "## Nominal runs", "",
          "| problem | payload (kg) | controller | Cartesian RMS / max (mm) | joint RMS (rad) | tau excess (N m) "
          "| qd excess (rad/s) | q excess (rad) | peak tau per joint (N m) | energy | near tau | near qd "
          "| fallbacks | inaccurate |", "|" + "---|" * 14]
    for r in sorted(nom, key=lambda r: (r["problem"], float(r["payload"]), r["controller"] != "qr")):
        md.append(f"| {r['problem']} | {float(r['payload']):g} | {r['controller']} | "
                  f"{float(r['cartesian_rms_mm']):.3f} / {float(r['cartesian_max_mm']):.3f} | "
                  f"{float(r['joint_rms_rad']):.2e} | {float(r['tau_limit_excess']):.3g} | "
                  f"{float(r['qd_limit_excess']):.3g} | {float(r['q_limit_excess']):.3g} | "
                  f"{fmt(_j(r, 'max_abs_tau'))} | "
                  f"{float(r['energy_tau2_Ts']):.4g} | {fmt(_j(r, 'near_tau'))} | {fmt(_j(r, 'near_qd'))} | "
                  f"{r['fallbacks']} | {r.get('inaccurate') or '-'} |")
    md += ["", "## What the limits cost and what they save", ""]
    by = {(r["problem"], float(r["payload"]), r["controller"]): r for r in nom}
    for (prob, payload, ctrl), r in sorted(by.items()):
        base = by.get((prob, payload, "qr"))
        if ctrl == "qr" or base is None:
            continue
        d_rms = float(r["cartesian_rms_mm"]) - float(base["cartesian_rms_mm"])
        md.append(f"- **{prob}, payload {payload:g} kg, {ctrl}**: Cartesian RMS error "
                  f"{float(base['cartesian_rms_mm']):.3f} mm (qr) -> {float(r['cartesian_rms_mm']):.3f} mm "
                  f"({d_rms:+.3f} mm); torque excess {float(base['tau_limit_excess']):.3g} -> "
                  f"{float(r['tau_limit_excess']):.3g} N m; speed excess {float(base['qd_limit_excess']):.3g} -> "
                  f"{float(r['qd_limit_excess']):.3g} rad/s; energy {float(base['energy_tau2_Ts']):.4g} -> "
                  f"{float(r['energy_tau2_Ts']):.4g}.")
    md += ["", "Where the limits bind and the constrained controllers' tracking errors are large (the fast move, "
           "`limits_fast_move`), the error comes from the reference, not from the solvers: the reference is timed "
           "by the path-parameter limits of `[path.limits]` (`v_max`, `a_max`, `j_max` of the path), which ignore "
           "the arm's joint limits of `[limits]`, so the limited arm falls behind it and the error is that lag. "
           "This study keeps the path law on purpose, so that the limits bind; it says nothing of how a "
           "constrained controller tracks a feasible reference. The limit-aware law (`time_law = \"limits\"`, "
           "docs/references.md) times the reference within the joint limits; "
           "[reference_timing.md](reference_timing.md) compares the two laws in the closed loop.",
           "", "## Monte Carlo", "",
           "Payload uniform in [0, 0.25] kg (unknown to the controller), plant masses and inertias scaled by a "
           "factor uniform in [0.9, 1.1], measurement noise 1e-4 rad and 1e-3 rad/s with one seed per sample. "
           "Mean ± standard deviation (max) over the samples.", "",
           "| problem | controller | samples | Cartesian RMS (mm) | tau excess (N m) | qd excess (rad/s) "
           "| runs exceeding tau_max | runs exceeding qd_max | energy |", "|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    for r in mc:
        groups[(r["problem"], r["controller"])].append(r)
    for (prob, ctrl), rs in sorted(groups.items()):
        def ms(k: str, rs: list[dict[str, str]] = rs) -> str:
            v = np.array([float(r[k]) for r in rs])
            return f"{v.mean():.3g} ± {v.std():.2g} ({v.max():.3g})"
        vt = sum(float(r["tau_limit_excess"]) > 1e-6 for r in rs)
        vq = sum(float(r["qd_limit_excess"]) > 1e-6 for r in rs)
        md.append(f"| {prob} | {ctrl} | {len(rs)} | {ms('cartesian_rms_mm')} | {ms('tau_limit_excess')} | "
                  f"{ms('qd_limit_excess')} | {vt}/{len(rs)} | {vq}/{len(rs)} | {ms('energy_tau2_Ts')} |")
    est = [r for r in rows if r["part"] == "estimation"]
    if est:
        md += ["", "## What estimation buys", "",
               "Each controller with the disturbance estimator off (the paper's: the raw measurement) and on "
               "(`[estimator] disturbance = \"input\"`, the default: a Kalman filter with an input "
               f"disturbance, docs/mpc.md). *payload*: 0.25 kg unknown to the controller; *noise*: {NOISE_Q:g} rad "
               f"and {10 * NOISE_Q:g} rad/s of measurement noise, which the filter is told. After-motion error: the "
               "largest Cartesian error from 0.3 s after the motion to the end of the run. Chatter: RMS over the "
               "steps of |Δτ| (N m per step, the applied torque).", "",
               "| problem | controller | case | estimator | Cartesian RMS / max (mm) | after motion (mm) "
               "| chatter (N m) |", "|---|---|---|---|---|---|---|"]
        for r in sorted(est, key=lambda r: (r["problem"], r["controller"] != "qr", r["controller"], r["case"])):
            what = r["case"].split("__")[3]
            md.append(f"| {r['problem']} | {r['controller']} | {what} | {r['estimator']} | "
                      f"{float(r['cartesian_rms_mm']):.3f} / {float(r['cartesian_max_mm']):.3f} | "
                      f"{float(r['after_motion_mm']):.4f} | {float(r['chatter_Nm']):.4g} |")
    law = [r for r in rows if r["part"] == "time law"]
    if law:
        md += ["", "## What the time law costs", "",
               "The path-parameter time law (`[path.limits]` only) against the limit-aware one (`[reference] "
               "time_law = \"limits\"`: TOPP-RA within the run's joint limits, docs/references.md), no payload.", "",
               "| problem | controller | time law | planned duration (s) | Cartesian RMS / max (mm) "
               "| path deviation max (mm) | tau excess (N m) | qd excess (rad/s) | energy |", "|" + "---|" * 9]
        for r in sorted(law, key=lambda r: (r["problem"], r["controller"] != "qr", r["controller"], r["time_law"])):
            md.append(f"| {r['problem']} | {r['controller']} | {r['time_law']} | "
                      f"{float(r['planned_duration_s']):.3f} | "
                      f"{float(r['cartesian_rms_mm']):.3f} / {float(r['cartesian_max_mm']):.3f} | "
                      f"{float(r['path_deviation_max_mm']):.3f} | {float(r['tau_limit_excess']):.3g} | "
                      f"{float(r['qd_limit_excess']):.3g} | {float(r['energy_tau2_Ts']):.4g} |")
        md += ["", "Energy is `sum tau^2 Ts` of the applied torques (N^2 m^2 s), as above. Excess is the largest "
               "amount by which the planned torque or the simulated speed passes its limit (negative: the margin "
               "left).", ""]
        for r in sorted(law, key=lambda r: r["problem"]):
            if r["controller"] == "qr" and r["time_law"] == "limits":
                kept = float(r["tau_limit_excess"]) <= 0.01 and float(r["qd_limit_excess"]) <= 1e-3
                md.append(f"- {r['problem']}: the unconstrained qr baseline on the limit-aware reference "
                          f"{'keeps' if kept else 'does not keep'} the limits (torque excess "
                          f"{float(r['tau_limit_excess']):.3g} N m, speed excess {float(r['qd_limit_excess']):.3g} "
                          "rad/s).")
    task_rows = [r for r in rows if r["part"] == "task space"]
    if task_rows:
        md += ["", "## What the task-space constraints keep", "",
               "The shipped problems with hard task-space constraints (docs/mpc.md, \"Task-space constraints\"), "
               "each run from its own file with its constraints and without them (`task = ()`). *Clearance*: the "
               "least signed distance of the constrained point to the constraint's region over the run "
               "(negative: inside, penetration), of the file's constraints in both runs; *held*: at least "
               f"{TASK_CLEARANCE_MM:g} mm. The unconstrained `qr` ignores every limit, the task-space ones too. "
               "*End error*: the point's distance from the path's end at the end of the run.", "",
               "| problem | controller | task constraints | least clearance (mm) | held | Cartesian RMS / max (mm) "
               "| end error (mm) | fallbacks |", "|" + "---|" * 8]
        for r in sorted(task_rows, key=lambda r: (r["problem"], r["controller"] != "qr", r["controller"],
                                                   r["task"] != "with")):
            c = float(r["task_clearance_mm"])
            md.append(f"| {r['problem']} | {r['controller']} | {r['task']} | {c:.3f} | "
                      f"{'yes' if c >= TASK_CLEARANCE_MM else 'no'} | "
                      f"{float(r['cartesian_rms_mm']):.3f} / {float(r['cartesian_max_mm']):.3f} | "
                      f"{float(r['end_error_mm']):.4f} | {r['fallbacks']} |")
    md += ["", "## Trajectories", ""]
    ctrls = sorted({r["controller"] for r in nom}, key=lambda c: c != "qr")
    for prob in sorted({r["problem"] for r in nom}):
        for payload in ("0", "0.25"):
            name = _overlay(out, prob, payload, ctrls)
            if name:
                md += [f"![{prob} payload {payload}]({name})", ""]
    md += ["## Limitations", "",
           "- One arm model and two or three paths; the Monte-Carlo part has few samples (see the count).",
           "- Excess is measured on the planned torque and on the simulated speeds; the applied torque is saturated.",
           "- Soft speed and position limits may be exceeded by design (exact L1 penalty), hard torque limits not.",
           ""]
    text = "\n".join(md)
    atomic_write_text(out / "study.md", text)
    atomic_write_text(out / "study.html", to_html(text, "constrained vs unconstrained"))
    return out / "study.md"


def main_study(out: Path, quick: bool, scheduler: str | None, problems: list[str] | None, backends: list[str] | None,
               mc_samples: int | None, max_steps: int | None, command: str, progress: bool = True,
               task_problems: list[str] | None = None) -> Path:
    """Run the study and write its report.

    The task-space part runs ``task_problems``; by default :data:`TASK_PROBLEMS` when no ``problems``
    are given, else those of ``problems`` whose files have task-space constraints.
    """
    if task_problems is None:
        task_problems = list(TASK_PROBLEMS) if not problems else [p for p in problems if _has_task(p)]
    problems = problems or ["paper_demo", "limits_fast_move"]
    constrained = backends or (["clarabel"] if quick else ["clarabel", "qpsolvers:daqp"])
    n_mc = mc_samples if mc_samples is not None else (2 if quick else 12)
    out.mkdir(parents=True, exist_ok=True)
    write_machine(out, {"command": command, "study": {"problems": problems, "controllers": ["qr", *constrained],
                                                      "mc_samples": n_mc, "max_steps": max_steps}})
    cases = make_cases(problems, constrained, n_mc, max_steps)
    cases += make_task_cases(task_problems, constrained, max_steps)
    run_study(out, cases, scheduler, progress=progress)
    return write_study_report(out)
