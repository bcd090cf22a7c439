"""COT success vs the number of condition clusters K, and fixed gamma against the adaptive one.

The paper's Figure 4: COT's K-means discretiser interpolates between the two couplings it
generalises, K = 1 (every window one condition: the condition term vanishes, COT is OT-CFM)
and K = |D| (every training window its own cluster: at a large condition weight a target is
only paired with the noise that drew its own condition, so the pairing is a random
permutation and COT is CFM). For each task this trains, on the same demos with the same
network, batch, learning rate, steps and seed (the task's agent settings, built by
`cot_gym.train.make_agent` as in ``benchmarks/success_vs_nfe.py``):

- COT with ``n_clusters`` K in 1, 8, 16, 64, 256 and |D|, at the default adaptive gamma;
- COT at K = 64 with three fixed gammas: 0.01, 0.03 and 0.1 times the adaptive gamma's
  mean on the adaptive K = 64 run's training batches. The cost is ``||x0 - x1||^2 +
  gamma^2 ||c0 - c1||^2`` and the adaptive gamma is ``10 mean||x0 - x1|| / mean||c0 -
  c1||`` per batch, so there the condition term is ~100x the spatial one and the pairing
  is already the hard limit (every target paired within its own cluster): on both tasks'
  batches any fixed gamma from 0.3x up pairs exactly as the adaptive one, so runs there
  would repeat the adaptive run. The three factors span the transition instead: 0.01x
  pairs mostly as OT does, 0.03x in between, 0.1x mostly (~85 %) within clusters;
- CFM (coupling ``independent``) and OT-CFM (``ot``) as the two reference lines.

K = |D| is realised by passing ``n_clusters`` = the number of training windows: the
discretiser (`agents.flow.conditions.ConditionDiscretizer`) then skips K-means and makes
every distinct window feature row its own centroid, i.e. each window's condition is its
own features (windows with identical features, if any, necessarily share one); the
realised K (distinct conditions) is recorded beside the asked one.

Each run is evaluated, from its saved EMA agent, at Euler NFE 1 and midpoint NFE 2 on
``--eval-episodes`` held-out seeds from 100000 with fresh seeded noise per chunk (the
success-vs-NFE protocol, `_runs.evaluate_sampler`): success rate and the task
score (push-T: mean max coverage; otherwise mean max reward). Beside them, measured on
``--batches`` training batches with no network involved (as ``pusht_recipe.py
couplings``): the coupling's mean squared pair distance ``||x0 - x1||^2`` relative to
independent pairing on the *same* batches, the share of targets paired as OT pairs them,
the share paired with the noise that drew their own condition, and the gamma used.

Default budgets, reduced to fit the 22 runs into about 75 minutes of one core (a run's
training costs 3-4.5 CPU minutes on pointmaze, about half that on push-T; evaluation
about half a minute):

- pointmaze-medium: 100 demos, 8,000 steps (CFM solves it there, ``diversity.md``; at 4,000
  steps CFM reached 76 % / 88 % success at Euler 1 / midpoint 2);
- push-T (keypoints): 200 demos, 4,000 steps of the MLP (``MlpPolicy``, lr 1e-3, batch 256
  on both tasks): **far below** the push-T recipes (``docs/results/pusht_recipe.md``); these
  policies are undertrained and the comparison is between couplings at that budget only.

Runs are cached as ``<out>/<task>/<run>-s<seed>/`` (``model.zip``, ``train.json``,
``coupling.json`` and ``evals.json``, all written atomically, via `_runs.train_run`
and its helpers), so a rerun skips what is done and a killed training continues from its
last checkpoint (every 5,000 steps; a shorter run restarts). The references (CFM, OT-CFM)
and COT at K = 64, 1 and |D| train first, so a sweep cut short has the ends of the curve.
``report`` rebuilds ``clusters.md``, ``clusters.json`` and ``clusters.png`` from the
cache; the md's notes section (after the marker) is kept.
``--quick`` runs the whole pipeline on tiny budgets (3 demos, 20 steps, 2 evaluation
episodes, 3 coupling batches) into ``runs/clusters_quick`` and its ``results/``.

    python benchmarks/clusters.py --tasks pointmaze-medium   # one task, default budget
    python benchmarks/clusters.py report                     # tables and plot only
    python benchmarks/clusters.py --quick --out /tmp/q       # a minute, for CI
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _clusters_report import plot, write_markdown
from _common import describe_machine, repo_relative, write_json
from _runs import (
    SHARED_SETTINGS,
    Budget,
    demo_dataset,
    evaluate_sampler,
    kept_demos,
    label_of,
    make_run_agent,
    run_all,
    train_run,
)
from _stats import compare
from scipy.spatial.distance import cdist

from agents.flow.coupling import ConditionalOTCoupling, Coupling, OTCoupling
from cot_gym.tasks import STATE_LEARNING_RATE, STATE_POLICY, get_task
from cot_gym.train import EVAL_SEED, TrainSettings, load_agent

#: Default budget per task, in the order the sweep runs them (see the module docstring).
TASKS = {
    "pointmaze-medium": Budget(demos=100, steps=8000),
    "pusht": Budget(demos=200, steps=4000),
}
#: What a task's default budget is short of, stated in the report.
BUDGET_NOTES = {
    "pusht": "reduced budget: the push-T recipe (docs/results/pusht_recipe.md) is 1000 demos "
    "and 80,000 steps; these runs are undertrained and compare couplings at this budget only",
}
QUICK_BUDGET = Budget(demos=3, steps=20)
QUICK_EVAL_EPISODES = 2
DEFAULT_EVAL_EPISODES = 50
DEFAULT_BATCHES = 20
QUICK_BATCHES = 3
#: The K sweep; None stands for |D|, every training window its own cluster.
CLUSTERS = (1, 8, 16, 64, 256, None)
#: Fixed gammas at K = 64, as multiples of the adaptive gamma's mean there.
GAMMA_FACTORS = (0.01, 0.03, 0.1)
GAMMA_K = 64
SAMPLERS = (("euler", 1), ("midpoint", 2))
COUPLING_FILE = "coupling.json"
RUN_FILE = "evals.json"
STEM = "clusters"


@dataclass(frozen=True)
class Variant:
    """One run of a task's sweep.

    Attributes:
        name: its folder stem and table label.
        method: ``cfm``, ``ot`` or ``cot`` (`cot_gym.train.METHODS`).
        n_clusters: COT's K; None: the number of training windows (|D|).
        gamma_factor: a fixed gamma of this times the adaptive one's mean at K = 64;
            None: the adaptive gamma.
    """

    name: str
    method: str
    n_clusters: int | None = GAMMA_K
    gamma_factor: float | None = None


def k_name(k: int | None) -> str:
    return "D" if k is None else str(k)


VARIANTS = (
    Variant("cfm", "cfm"),
    Variant("ot", "ot"),
    *(Variant(f"cot-k{k_name(k)}", "cot", k) for k in CLUSTERS),
    *(Variant(f"cot-k{GAMMA_K}-g{f:g}x", "cot", GAMMA_K, f) for f in GAMMA_FACTORS),
)
#: The adaptive K = 64 run whose gamma the fixed ones scale.
GAMMA_REFERENCE = f"cot-k{GAMMA_K}"
#: Trained first (the rest follow in the sweep's order).
RUN_FIRST = ("cfm", "ot", GAMMA_REFERENCE, "cot-k1", "cot-kD")


# ---------------------------------------------------------------- coupling diagnostics
class _Recording(Coupling):
    """A coupling that keeps the last batch it paired: raw noise, targets, conditions."""

    name = "recording"

    def __init__(self, inner: Coupling) -> None:
        self.inner = inner
        self.last: dict[str, Any] = {}

    def pair(self, x0, x1, cond=None, rng=None):
        cond0 = None
        if isinstance(self.inner, ConditionalOTCoupling):
            index, cond0 = self.inner.pair_with_conditions(x0, x1, cond, rng)
        else:
            index = self.inner.pair(x0, x1, cond, rng)
        self.last = {"x0": x0, "x1": x1, "cond": cond, "cond0": cond0, "index": index}
        return index


def coupling_stats(agent: Any, windows: Any, batches: int, seed: int) -> dict[str, Any]:
    """How ``agent``'s coupling pairs ``batches`` training batches (no network involved).

    The batches are the agent's own (its batch builder, its fitted conditions), drawn from
    ``rng([seed, b])``; every coupling sees the same targets and raw noise there, so the
    independent pairing's cost and OT's pairing are computed on exactly those batches.

    Returns:
        ``pair_cost`` (mean ``||x0 - x1||^2`` of the built pairs), ``independent_pair_cost``
        and ``ot_pair_cost`` on the same batches, ``pair_cost_ratio`` (to independent),
        ``ot_agreement`` (share of targets given OT's noise), and for COT
        ``own_condition_share`` (share of targets whose noise drew their own condition),
        the gamma used (mean, min, max over batches), ``n_windows`` and the realised K.
    """
    start = time.process_time()
    conditions = agent._prepare_training(windows)
    builder = agent._batch_builder(windows, conditions)
    recording = _Recording(builder.coupling)
    builder.coupling = recording
    ot = OTCoupling()
    costs, independent, ot_costs, agree, own, gammas = [], [], [], [], [], []
    for b in range(batches):
        builder(np.random.default_rng([seed, b]))
        r = recording.last
        n = len(r["x1"])
        x0, x1 = r["x0"].reshape(n, -1), r["x1"].reshape(n, -1)
        index = r["index"]
        ot_index = ot.pair(x0, x1)
        costs.append(float(((x0[index] - x1) ** 2).sum(1).mean()))
        independent.append(float(((x0 - x1) ** 2).sum(1).mean()))
        ot_costs.append(float(((x0[ot_index] - x1) ** 2).sum(1).mean()))
        agree.append(float(np.mean(index == ot_index)))
        if r["cond0"] is not None:
            cond = r["cond"].reshape(n, -1).astype(np.float64)
            cond0 = r["cond0"]
            own.append(float(np.mean(np.all(cond0[index] == cond, axis=1))))
            spatial = cdist(x0.astype(np.float64), x1.astype(np.float64), "sqeuclidean")
            gammas.append(recording.inner.resolve_gamma(spatial, cdist(cond0, cond, "sqeuclidean")))
    stats: dict[str, Any] = {
        "batches": batches,
        "batch_size": agent.config.batch_size,
        "seed": seed,
        "n_windows": len(windows),
        "n_clusters_realised": None if conditions is None else len(np.unique(conditions, axis=0)),
        "pair_cost": float(np.mean(costs)),
        "independent_pair_cost": float(np.mean(independent)),
        "ot_pair_cost": float(np.mean(ot_costs)),
        "pair_cost_ratio": float(np.mean(costs) / np.mean(independent)),
        "ot_agreement": float(np.mean(agree)),
        "own_condition_share": float(np.mean(own)) if own else None,
        "gamma": None
        if not gammas
        else {"mean": float(np.mean(gammas)), "min": min(gammas), "max": max(gammas)},
        "cpu_s": time.process_time() - start,
    }
    return stats


# ----------------------------------------------------------------------------- planning
def base_settings(task: str, budget: Budget, seed: int) -> TrainSettings:
    # The MLP on both tasks (push-T's recipe is now the U-Net): the sweep's budgets and
    # committed numbers are the MLP's.
    return TrainSettings(
        task=task,
        obs_mode=get_task(task).default_obs_mode,
        method="cot",
        policy=STATE_POLICY,
        learning_rate=STATE_LEARNING_RATE,
        steps=budget.steps,
        seed=seed,
        device="cpu",
        num_workers=0,
    )


def plan_task(
    task: str, budget: Budget, seed: int, out: Path, batches: int
) -> list[tuple[Variant, TrainSettings, dict[str, Any]]]:
    """Collect the demos, measure every variant's coupling (cached in ``coupling.json``)
    and return each variant's settings and extra agent kwargs (the fixed gammas)."""
    base = base_settings(task, budget, seed)
    dataset = demo_dataset(task, base.obs_mode, budget.demos, out / "datasets")
    windows = None
    gamma_ref: float | None = None
    plan = []
    # The adaptive K = 64 run is measured before the fixed gammas that scale its gamma.
    for v in sorted(VARIANTS, key=lambda v: v.gamma_factor is not None):
        run_dir = out / task / f"{v.name}-s{seed}"
        path = run_dir / COUPLING_FILE
        cached = json.loads(path.read_text()) if path.exists() else None
        if windows is None and (v.n_clusters is None or cached is None):
            windows = _windows(base, dataset)
        n_clusters = len(windows) if v.n_clusters is None else v.n_clusters
        kwargs: dict[str, Any] = {}
        if v.gamma_factor is not None:
            if gamma_ref is None:
                raise RuntimeError(f"{GAMMA_REFERENCE} must be planned before {v.name}")
            kwargs["gamma"] = float(f"{v.gamma_factor * gamma_ref:.2g}")
        settings = replace(base, method=v.method, n_clusters=n_clusters)
        key = {
            "settings": asdict(settings),
            "agent_kwargs": kwargs,
            "dataset": str(dataset),
            "batches": batches,
        }
        if cached is None or cached["key"] != key:
            if windows is None:
                windows = _windows(base, dataset)
            agent = make_run_agent(settings, kwargs)
            stats = coupling_stats(agent, windows, batches, seed)
            cached = {"key": key, "stats": stats}
            write_json(path, cached)
            s = stats
            print(
                f"coupling {task} {v.name}: K {s['n_clusters_realised']}, pair cost ratio "
                f"{s['pair_cost_ratio']:.3f}, OT agreement {s['ot_agreement']:.2f}, own "
                f"condition {s['own_condition_share']}, gamma {s['gamma']}",
                flush=True,
            )
        if v.name == GAMMA_REFERENCE:
            gamma_ref = cached["stats"]["gamma"]["mean"]
        plan.append((v, settings, kwargs))
    # Run the references and the sweep's ends first, so a cut-short sweep has them.
    order = [*RUN_FIRST, *(v.name for v in VARIANTS if v.name not in RUN_FIRST)]
    return sorted(plan, key=lambda p: order.index(p[0].name))


def _windows(settings: TrainSettings, dataset: Path) -> Any:
    """The training windows of ``dataset`` as the task's agent builds them."""
    import minari

    from agents.data import Demonstrations

    agent = make_run_agent(settings)
    return agent._setup(Demonstrations.from_dataset(minari.MinariDataset(dataset / "data")))


# ------------------------------------------------------------------------------ running
def run_variant(
    task: str,
    name: str,
    settings: TrainSettings,
    agent_kwargs: dict[str, Any],
    gamma_factor: float | None,
    budget: Budget,
    eval_episodes: int,
    out: Path,
    quick: bool,
) -> None:
    """Train (or reuse) one variant and record its missing evaluations in ``evals.json``."""
    dataset = demo_dataset(task, settings.obs_mode, budget.demos, out / "datasets")
    run_dir = out / task / f"{name}-s{settings.seed}"
    train_cpu_s = train_run(settings, dataset, run_dir, agent_kwargs)
    if train_cpu_s is not None:
        print(f"trained {task} {run_dir.name} in {train_cpu_s / 60:.1f} CPU min", flush=True)
    path = run_dir / RUN_FILE
    if path.exists() and train_cpu_s is None:
        run = json.loads(path.read_text())
    else:
        coupling = json.loads((run_dir / COUPLING_FILE).read_text())["stats"]
        agent = load_agent(run_dir / "model.zip").config
        run = {
            "task": task,
            "run": name,
            "method": settings.method,
            "seed": settings.seed,
            "obs_mode": settings.obs_mode,
            "n_clusters": settings.n_clusters if settings.method == "cot" else None,
            "n_clusters_is_windows": settings.method == "cot"
            and settings.n_clusters == coupling["n_windows"],
            "gamma": agent.gamma if settings.method == "cot" else None,
            "gamma_factor": gamma_factor,
            "demos_collected": budget.demos,
            "demos": kept_demos(dataset),
            "steps": budget.steps,
            "quick": quick,
            "train_cpu_s": train_cpu_s,
            "train_wall_s": json.loads((run_dir / "train.json").read_text()).get("train_wall_s"),
            "machine": describe_machine(),
            "trained_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "agent": asdict(agent),
            "coupling": coupling,
            "evals": {},
        }
        write_json(path, run)
    for solver, nfe in SAMPLERS:
        label = label_of(solver, nfe)
        old = run["evals"].get(label)
        if old is not None and (old["n_episodes"], old["first_seed"]) == (eval_episodes, EVAL_SEED):
            continue
        start = time.process_time()
        record = evaluate_sampler(
            run_dir / "model.zip", task, settings.obs_mode, solver, nfe, eval_episodes, not quick
        )
        record["cpu_s"] = time.process_time() - start
        run["evals"][label] = record
        write_json(path, run)
        print(
            f"evaluated {task} {run_dir.name} {label}: success {record['success']:.2f}, "
            f"{record['score_name']} {record['score']:.3f}",
            flush=True,
        )


# ------------------------------------------------------------------------------- report
def load_runs(out: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """Every cached run under ``out`` as ``{task: {run: record}}`` (training seed 0 first)."""
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    for path in sorted(out.glob(f"*/*-s*/{RUN_FILE}")):
        run = json.loads(path.read_text())
        runs.setdefault(run["task"], {}).setdefault(run["run"], run)
    return runs


def summarise_task(task: str, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One task's rows (in sweep order), comparisons with CFM and OT-CFM, and what is missing."""
    order = [v.name for v in VARIANTS]
    rows = {}
    for name in sorted(runs, key=lambda n: order.index(n) if n in order else len(order)):
        r = runs[name]
        c = r["coupling"]
        row: dict[str, Any] = {
            "method": r["method"],
            "n_clusters": r["n_clusters"],
            "n_clusters_is_windows": r["n_clusters_is_windows"],
            "n_clusters_realised": c["n_clusters_realised"],
            "gamma": r["gamma"],
            "gamma_factor": r["gamma_factor"],
            "gamma_used": c["gamma"],
            "pair_cost_ratio": c["pair_cost_ratio"],
            "ot_agreement": c["ot_agreement"],
            "own_condition_share": c["own_condition_share"],
            "train_cpu_s": r["train_cpu_s"],
            "eval_cpu_s": sum(e.get("cpu_s", 0.0) for e in r["evals"].values()),
            "coupling_cpu_s": c["cpu_s"],
            "samplers": {},
        }
        for label, e in r["evals"].items():
            cell = {"success": e["success"], "score": e["score"], "n_episodes": e["n_episodes"]}
            for ref in ("cfm", "ot"):
                other = runs.get(ref, {}).get("evals", {}).get(label)
                if other is not None and name != ref and e["n_episodes"] > 1:
                    cell[f"vs_{ref}"] = {
                        m: compare(
                            [float(x) for x in e[f"episode_{m}"]],
                            [float(x) for x in other[f"episode_{m}"]],
                        )
                        for m in ("success", "score")
                    }
            row["samplers"][label] = cell
        rows[name] = row
    first = next(iter(runs.values()))
    missing = [v.name for v in VARIANTS if v.name not in runs]
    missing += [
        f"{n} {label_of(*s)}"
        for n, r in runs.items()
        for s in SAMPLERS
        if label_of(*s) not in r["evals"]
    ]
    notes = []
    if any(r["quick"] for r in runs.values()):
        notes.append("quick mode (tiny budgets): these numbers say nothing about the methods")
    elif task in BUDGET_NOTES:
        notes.append(BUDGET_NOTES[task])
    if len({(r["demos"], r["steps"], json.dumps(_shared(r["agent"]))) for r in runs.values()}) > 1:
        notes.append("runs differ in demos, steps or agent settings")
    if missing:
        notes.append("missing: " + ", ".join(missing))
    return {
        "obs_mode": first["obs_mode"],
        "demos": first["demos"],
        "demos_collected": first["demos_collected"],
        "steps": first["steps"],
        "seed": first["seed"],
        "n_windows": first["coupling"]["n_windows"],
        "agent": _shared(first["agent"]),
        "score_name": next(
            (e["score_name"] for r in runs.values() for e in r["evals"].values()), "score"
        ),
        "eval_episodes": sorted(
            {e["n_episodes"] for r in runs.values() for e in r["evals"].values()}
        ),
        "train_cpu_min": sum(r["train_cpu_s"] or 0.0 for r in runs.values()) / 60,
        "eval_cpu_min": sum(row["eval_cpu_s"] for row in rows.values()) / 60,
        "train_wall_min": sum(r["train_wall_s"] or 0.0 for r in runs.values()) / 60,
        "eval_wall_min": sum(e["wall_s"] for r in runs.values() for e in r["evals"].values()) / 60,
        "trained": [
            min(r["trained_at"] for r in runs.values()),
            max(r["trained_at"] for r in runs.values()),
        ],
        "machines": sorted({r["machine"] for r in runs.values()}),
        "notes": notes,
        "runs": rows,
    }


def _shared(agent: dict[str, Any]) -> dict[str, Any]:
    return {k: agent.get(k) for k in SHARED_SETTINGS}


def report(out: Path, results_dir: Path, batches: int) -> None:
    """Write ``clusters.md``, ``.json`` and ``.png`` to ``results_dir`` from the cache."""
    runs = load_runs(out)
    if not runs:
        raise SystemExit(f"no runs under {out}")
    order = [t for t in TASKS if t in runs] + sorted(set(runs) - set(TASKS))
    tasks = {task: summarise_task(task, runs[task]) for task in order}
    results = {
        "config": {
            "out": repo_relative(out),
            "batches": batches,
            "machines": sorted({m for t in tasks.values() for m in t["machines"]}),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        },
        "tasks": tasks,
    }
    results_dir.mkdir(parents=True, exist_ok=True)
    write_json(results_dir / f"{STEM}.json", results)
    write_markdown(results, results_dir / f"{STEM}.md", SAMPLERS)
    plot(results, results_dir / f"{STEM}.png", SAMPLERS)
    print(f"wrote {results_dir / STEM}.md, .json and .png", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("command", nargs="?", choices=["run", "report"], default="run")
    parser.add_argument("--tasks", nargs="+", choices=list(TASKS), default=None)
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps (all tasks)")
    parser.add_argument("--episodes", type=int, default=None, help="demos collected (all tasks)")
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--batches", type=int, default=None, help="coupling diagnostic batches")
    parser.add_argument("--jobs", type=int, default=1, help="runs side by side (one a core)")
    parser.add_argument("--quick", action="store_true", help="tiny budgets (CI)")
    parser.add_argument("--out", default=None, help="runs folder")
    parser.add_argument("--results", default=None, help="where the md, JSON and PNG go")
    args = parser.parse_args(argv)
    out = Path(args.out or ("runs/clusters_quick" if args.quick else "runs/clusters")).resolve()
    results = (
        Path(args.results)
        if args.results
        else (out / "results" if args.quick else Path("docs/results"))
    )
    batches = args.batches or (QUICK_BATCHES if args.quick else DEFAULT_BATCHES)
    torch.set_num_threads(1)
    if args.command == "run":
        eval_episodes = args.eval_episodes or (
            QUICK_EVAL_EPISODES if args.quick else DEFAULT_EVAL_EPISODES
        )
        for task in args.tasks or list(TASKS):
            default = QUICK_BUDGET if args.quick else TASKS[task]
            budget = Budget(args.episodes or default.demos, args.steps or default.steps)
            units = [
                (
                    task,
                    v.name,
                    settings,
                    kwargs,
                    v.gamma_factor,
                    budget,
                    eval_episodes,
                    out,
                    args.quick,
                )
                for v, settings, kwargs in plan_task(task, budget, args.seed, out, batches)
            ]
            run_all(units, args.jobs, run_variant)
            report(out, results, batches)  # each task's results as soon as they are in
        return
    report(out, results, batches)


if __name__ == "__main__":
    main()
