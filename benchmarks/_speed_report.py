"""`speed.py`'s report: the ratios it states and the markdown of `docs/results/speed*.md`,
from the results dict `speed.json` holds."""

from __future__ import annotations

from typing import Any

from _speed_setup import (
    CONTENTION_MODES,
    HAVE_ORT,
    LOWDIM_NETS,
    N_ACT,
    PCA_LIMIT_BYTES,
    TARGETS_MS,
)


def best_path(row: dict) -> str:
    """The fastest of the row's fast paths (TorchScript, ONNX Runtime) by median."""
    paths = [p for p in ("fast", "onnxruntime") if p in row]
    return min(paths, key=lambda p: row[p]["median_ms"])


def ratios(results: dict) -> dict[str, Any]:
    rows = {(r["network"], r["method"], r["nfe"]): r for r in results["latency"]}
    lat = {key: r["fast"]["median_ms"] for key, r in rows.items()}
    out: dict[str, Any] = {
        "dp100_over_cot2": {
            net: lat[(net, "DP", 100)] / lat[(net, "COT", 2)]
            for net, _, _ in lat
            if (net, "COT", 2) in lat
        },
        "eager_over_fast": {
            f"{r['network']}, {r['method']} {r['solver']} {r['nfe']}": r["eager"]["median_ms"]
            / r["fast"]["median_ms"]
            for r in results["latency"]
        },
        "best_over_target": {
            f"{net}, COT NFE {nfe}": {
                "path": (path := best_path(rows[(net, method, nfe)])),
                "ratio": rows[(net, method, nfe)][path]["median_ms"] / target,
            }
            for (net, method, nfe), target in TARGETS_MS.items()
            if (net, method, nfe) in rows
        },
    }
    speedup = min(out["dp100_over_cot2"][net] for net in LOWDIM_NETS)
    out["checks"] = {
        "COT NFE 2 >= 10x faster per chunk than DP NFE 100 (MLP, U-Net cpu and dp)": speedup >= 10,
        "fast path faster than eager on every row": min(out["eager_over_fast"].values()) > 1,
    }
    if HAVE_ORT:
        out["fast_over_onnxruntime"] = {
            f"{r['network']}, {r['method']} {r['solver']} {r['nfe']}": r["fast"]["median_ms"]
            / r["onnxruntime"]["median_ms"]
            for r in results["latency"]
        }
        out["checks"]["ONNX Runtime faster than TorchScript on every U-Net row"] = (
            min(v for k, v in out["fast_over_onnxruntime"].items() if "U-Net" in k) > 1
        )
    out["checks"]["every issue-12 target met on the best fast path"] = all(
        v["ratio"] <= 1 for v in out["best_over_target"].values()
    )
    if "defaults" in results:
        d = results["defaults"]
        out["checks"].update(
            {
                "default path, U-Net cpu COT NFE 2: <= 6x a matmul of the same FLOPs": (
                    d["unet_cpu_cot2_default_ms"] <= 6 * d["matmul_ms"]
                ),
                "default path, U-Net dp: per network call <= an eager 2-thread forward": (
                    d["dp_default_per_call_ms"] <= d["dp_eager_forward_2_threads_ms"]
                ),
            }
        )
    if "training" in results:
        train = {(r["network"], r["method"]): r["median_ms"] for r in results["training"]}
        coupling = {k: v["median_ms"] for k, v in results["coupling_overhead"].items()}
        cot_builder = results["data"][0]["samples_per_s"]
        out["coupling_overhead"] = {
            f"num_workers={w}": coupling[f"cot, num_workers={w}"]
            / coupling[f"independent, num_workers={w}"]
            - 1
            for w in (1, 0)
        }
        # Both at batch 256: samples/s of the builder over samples/s of the step.
        out["data_over_step"] = {
            net: cot_builder * train[(net, "COT")] / 1e3 / 256 for net in LOWDIM_NETS
        }
        out["checks"].update(
            {
                "COT coupling adds < 10% to the cpu U-Net step (num_workers=1)": (
                    out["coupling_overhead"]["num_workers=1"] < 0.10
                ),
                "data pipeline >= 10x the training step's samples/s (default dp U-Net)": (
                    out["data_over_step"]["U-Net dp"] >= 10
                ),
                "image PCA fit peak RSS < 2 GB": (
                    results["pca"]["peak_rss_bytes"] < PCA_LIMIT_BYTES
                ),
            }
        )
    return out


def defaults_markdown(results: dict) -> list[str]:
    """Issue 26's targets for the default path (absent from runs before it had one)."""
    if "defaults" not in results:
        return []
    d = results["defaults"]
    return [
        "## The default path (what `predict` does with no settings; issue 26's targets)",
        "",
        "| reference | default path ms | reference ms | default / reference | target |",
        "|---|---:|---:|---:|---:|",
        f"| U-Net cpu, COT midpoint NFE 2 chunk vs `torch.mm` {d['matmul_n']}^3 (same FLOPs), "
        f"1 thread | {d['unet_cpu_cot2_default_ms']:.2f} | {d['matmul_ms']:.2f} | "
        f"{d['unet_cpu_cot2_default_ms'] / d['matmul_ms']:.2f}x | <= 6x |",
        f"| U-Net dp, per network call (COT NFE 2 chunk / 2) vs an eager batch-1 forward, "
        f"2 torch threads | {d['dp_default_per_call_ms']:.2f} | "
        f"{d['dp_eager_forward_2_threads_ms']:.2f} | "
        f"{d['dp_default_per_call_ms'] / d['dp_eager_forward_2_threads_ms']:.2f}x | <= 1x |",
        "",
        "The eager forward is the computation an eager PyTorch Diffusion Policy (LeRobot's, for "
        "one) runs per denoising step on the same network; LeRobot itself pins an older torch "
        "and is not installed here.",
        "",
    ]


def _ms(stats: dict | None) -> str:
    return "" if stats is None else f"{stats['median_ms']:.2f} / {stats['p95_ms']:.2f}"


def markdown(results: dict) -> str:
    m, r, cfg = results["machine"], results["ratios"], results["config"]
    has_default = all("default" in row for row in results["latency"])
    # The benchmark's own process keeps about one core busy: load beyond that is others'.
    # The contention section's busy loops load the machine for a minute after it; with
    # --quick it is the last section, so the reading before it is the end's.
    end = m["load_average_end"]
    if cfg["quick"] and "load_average_before_contention" in m:
        end = m["load_average_before_contention"]
    shared = m["load_average_start"] > 1.5 or end > 1.5
    mode = " **(--smoke: tiny counts, not a result)**" if cfg["smoke"] else ""
    mode += " (--quick: inference sections only)" if cfg["quick"] else ""
    lines = [
        "# Speed: COT Policy vs Diffusion Policy on CPU",
        "",
        f"Machine: {m['description']}; {m['date_utc']}. "
        f"1-min load average {m['load_average_start']:.1f} at the start, "
        f"{end:.1f} at the end"
        + (" of the sections before the contention one" if end != m["load_average_end"] else "")
        + (
            ": **the machine was shared with other jobs during the run**, so absolute times "
            "are inflated and noisy; read the ratios between rows of this run."
            if shared
            else "."
        ),
        "",
        "Synthetic data with push-T's shapes: chunks of 16 x 2-D actions, obs windows of 2 "
        "frames (a 5-D state, or a 96x96 RGB camera + 2-D agent position); 8 actions "
        "executed per chunk. Generated by `python benchmarks/speed.py`"
        + mode
        + f"; wall time {results['wall_s'] / 60:.1f} min. The process runs "
        f"{m['torch_threads']} torch thread(s) (`--threads`); `predict` runs with the "
        'library default `predict_threads="auto"` (`agents.common.threads`: one torch '
        "thread; ONNX Runtime every core from 20M parameters, its threads not spinning).",
        "",
        "## Checks",
        "",
        *[f"- [{'x' if ok else ' '}] {name}" for name, ok in r["checks"].items()],
        "",
        "## Issue 12's targets (best fast path, median per chunk, batch 1)",
        "",
        "| row | target ms | path | measured / target |",
        "|---|---:|---|---:|",
        *[
            f"| {net}, {method} NFE {nfe} | {target:.0f} | {PATH_NAMES[best['path']]} | "
            f"{best['ratio']:.2f} |"
            for (net, method, nfe), target in TARGETS_MS.items()
            if (best := r["best_over_target"].get(f"{net}, COT NFE {nfe}")) is not None
        ],
        "",
        *defaults_markdown(results),
        "## Predict latency per chunk (batch 1, warm, CPU)",
        "",
        "Public `agent.predict` on one obs window (validation, normalisation, encoder, sampler, "
        "unnormalisation) on "
        + (
            'the default path (nothing set: `predict_backend="auto"`, in brackets the '
            "backend it chose), "
            if has_default
            else ""
        )
        + "the eager path (`agent.fast_predict = False`), the TorchScript fast "
        "path (the fixed-NFE sampler traced to one TorchScript graph, "
        "`agents.common.inference`) and the ONNX Runtime fast path "
        '(`agent.predict_backend = "onnxruntime"`, `agents.common.onnx_runtime`), and the '
        "`agent.export` artifacts called on the same window (numpy to tensors included): "
        "`policy.pt` under torch, `policy.onnx` in an ONNX Runtime session (one thread). "
        "Cells: median / p95 ms per chunk. Per env step = the best fast path's median / 8 "
        "executed actions.",
        "",
        "| network | method | sampler | NFE | "
        + ("default (backend) | " if has_default else "")
        + "eager | fast (TorchScript) | fast (ONNX Runtime) "
        "| exported .pt | exported .onnx | eager / best | per env step ms | calls |",
        "|---|---|---|---:|"
        + ("---:|" if has_default else "")
        + "---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in results["latency"]:
        best = row[best_path(row)]["median_ms"]
        default = (
            f"{_ms(row['default'])} ({row['default_backend'].split(': ')[-1]}) | "
            if has_default
            else ""
        )
        lines.append(
            f"| {row['network']} | {row['method']} | {row['solver']} | {row['nfe']} | {default}"
            f"{_ms(row['eager'])} | {_ms(row['fast'])} | {_ms(row.get('onnxruntime'))} | "
            f"{_ms(row.get('exported'))} | {_ms(row.get('exported_onnx'))} | "
            f"{row['eager']['median_ms'] / best:.2f}x | {best / N_ACT:.3f} | {row['fast']['n']} |"
        )
    lines += [
        "",
        "DP NFE 100 / COT NFE 2 per chunk (TorchScript fast path, median): "
        + ", ".join(f"{net} **{x:.0f}x**" for net, x in r["dp100_over_cot2"].items())
        + ". With images the ResNet-18 encoder runs once per chunk whatever the NFE, which "
        "bounds the ratio.",
        "",
        *hardware_markdown(results),
        "## Sampler graph backends (midpoint NFE 2, batch 1)",
        "",
        "The `ChunkSampler` module (normalise, encode, 2 network calls, unnormalise) called "
        "directly under `torch.inference_mode`. First call: tracing / compilation included "
        "for `torch.compile` (the trace itself is done before). Max |diff| against the eager "
        "module. The plain trace is what `predict` and `export` use: exact, built in under a "
        "second, sharing the live weights (so learning and `load_state_dict` reach it "
        "without a rebuild) and running on plain torch. `freeze` copies the weights into the "
        "graph (a rebuild after every weight change); `freeze_for_cpu` (freeze, then "
        "`torch.jit.optimize_for_inference`: oneDNN convolutions) is what `predict` runs for "
        "image policies on the CPU, where the ResNet-18 encoder gains from it (the images rows "
        "of the latency table); on these 1-D networks it is its own row; "
        "`torch.compile` needs a C++ toolchain "
        "and its first call is the build; `torch.jit.script` does not compile these "
        "networks as written. ONNX Runtime runs the same graph exported to ONNX (the "
        "optional `onnx` extra), after `agents.common.onnx_graph.optimize_for_cpu` "
        "rewrites its 1-D convolutions as 1 x k 2-D ones (ONNX Runtime's blocked kernels) "
        "and Mish's Softplus as one Exp; the exporter's graph unrewritten is its own row. "
        "Its session holds a copy of the weights, so `predict` rebuilds it after every "
        "weight change.",
        "",
        "| network | backend | median ms | p95 ms | first call s | max abs diff |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for row in results["backends"]:
        if "note" in row:
            lines.append(f"| {row['network']} | {row['backend']} | {row['note']} | | | |")
        else:
            lines.append(
                f"| {row['network']} | {row['backend']} | {row['median_ms']:.3f} | "
                f"{row['p95_ms']:.3f} | {row['first_call_s']:.2f} | {row['max_abs_diff']:.1e} |"
            )
    lines += [
        "",
        "## Optimiser step and EMA update (one update on random gradients)",
        "",
        "`agents` builds AdamW with `fused=True` (CPU and CUDA) and updates the EMA with one "
        "`torch._foreach_lerp_`; the loss is read once per log interval, not every step "
        "(no per-step device sync on CUDA). Seeded CPU training stays bit-reproducible "
        "(`tests/agents/test_reproducibility.py`).",
        "",
        "| network | update | median ms | p95 ms | calls |",
        "|---|---|---:|---:|---:|",
        *[
            f"| {row['network']} | {row['update']} | {row['median_ms']:.3f} | "
            f"{row['p95_ms']:.3f} | {row['n']} |"
            for row in results["optimizer"]
        ],
        "",
        "## Contention defaults, before / after",
        "",
        'Each mode in a fresh process: batch-1 `predict` of the "cpu" U-Net at midpoint NFE '
        "2, and the MLP's training step (batch 256, batches built in-process), with no extra "
        "load and with one busy-loop process per core started by the benchmark (the machine's "
        "own load comes on top). Modes: "
        + "; ".join(f"**{k}**: {v}" for k, v in CONTENTION_MODES.items())
        + ". Cells: median / p95 ms.",
        "",
        "| busy loops | mode | torch threads | predict ms / chunk | train ms / step |",
        "|---:|---|---:|---:|---:|",
        *[
            f"| {row['busy_loops']} | {row['mode']} | {row['torch_threads']} | "
            f"{_ms(row['predict'])} | {_ms(row['train'])} |"
            for row in results["contention"]
        ],
        "",
    ]
    if "threads" in results:
        lines += threads_markdown(results["threads"])
    if "training" in results:
        lines += training_markdown(results)
    return "\n".join(lines)


def threads_markdown(rows: list[dict]) -> list[str]:
    """The predict-threads table: idle and busy cells side by side per configuration."""
    cells: dict[tuple, dict[int, dict]] = {}
    for row in rows:
        key = (row["network"], row["backend"], row["threads"], row["spinning"], row["auto"])
        cells.setdefault(key, {})[row["busy_loops"]] = row
    busy = max((row["busy_loops"] for row in rows), default=0)
    lines = [
        "## Predict threads per network",
        "",
        "Batch-1 `predict` at midpoint NFE 2 (the process's torch threads raised to the core "
        "count for this section, so `predict_threads` is what limits them), on the idle "
        f"machine and beside {busy} busy-loop processes (one per core). *auto*: the count "
        '`predict_threads="auto"` picks for that network. ONNX Runtime rows are the '
        "library's session (spin-waiting off when it has several threads) unless marked "
        "*spinning* (ONNX Runtime's default, timed on the session directly). Cells: median / "
        "p95 ms per chunk.",
        "",
        f"| network | backend | threads | idle | {busy} busy loops |",
        "|---|---|---:|---:|---:|",
    ]
    for (network, backend, threads, spinning, auto), by_busy in cells.items():
        name = {"torchscript": "TorchScript", "onnxruntime": "ONNX Runtime"}[backend]
        name += ", spinning" if spinning else ""
        mark = " (auto)" if auto else ""
        idle, loaded = by_busy.get(0), by_busy.get(busy)
        lines.append(
            f"| {network} | {name} | {threads}{mark} | {_ms(idle)} | "
            f"{_ms(loaded) if busy else '-'} |"
        )
    return [*lines, ""]


PATH_NAMES = {"fast": "TorchScript", "onnxruntime": "ONNX Runtime"}


def hardware_markdown(results: dict) -> list[str]:
    """How far the best batch-1 forward is from this core's compute and memory floors."""
    hw = results["hardware"]
    euler1 = {
        r["network"]: r[best_path(r)]["median_ms"]
        for r in results["latency"]
        if (r["method"], r["nfe"]) == ("COT", 1)
    }
    lines = [
        "## How close to the hardware (one core, batch 1)",
        "",
        f"This core: {hw['bandwidth_gb_s']:.1f} GB/s memory bandwidth (a 256 MiB numpy copy, "
        f"read + write) and {hw['matmul_gflop_s']:.0f} GFLOP/s float32 matmul (1024^3 "
        "`torch.mm`, one thread). A batch-1 forward must at least do its FLOPs at that rate "
        "(compute floor) and, when its weights exceed the last-level cache, read every "
        "weight from memory once (memory floor). The measured column is the whole Euler-1 "
        "chunk on the best fast path (one forward plus normalisation, encoder and "
        "unnormalisation).",
        "",
        "| network | parameters | weights MB | MFLOP / forward | compute floor ms "
        "| memory floor ms | measured Euler-1 chunk ms | measured / max floor |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, net in hw["networks"].items():
        compute_ms = net["flops"] / (hw["matmul_gflop_s"] * 1e9) * 1e3
        memory_ms = net["weight_bytes"] / (hw["bandwidth_gb_s"] * 1e9) * 1e3
        measured = euler1.get(name)
        ratio = "" if measured is None else f"{measured / max(compute_ms, memory_ms):.1f}x"
        lines.append(
            f"| {name} | {net['parameters']:,} | {net['weight_bytes'] / 1e6:.1f} | "
            f"{net['flops'] / 1e6:.1f} | {compute_ms:.3f} | {memory_ms:.3f} | "
            f"{'' if measured is None else f'{measured:.3f}'} | {ratio} |"
        )
    return [*lines, ""]


def training_markdown(results: dict) -> list[str]:
    """The training, coupling, data and PCA sections of the report."""
    r, cfg = results["ratios"], results["config"]
    lines = [
        "## Training step (median wall time between consecutive `learn` steps)",
        "",
        "Batches built in one DataLoader worker (`num_workers=1`); EMA on. Images: "
        '`CnnUnetPolicy` with the **"cpu" U-Net preset** (down_dims 64/128/256) and one '
        "ResNet-18 (GroupNorm) on 84x84 crops; DP's image network (`dp-image`) does not "
        "train in useful time on this CPU.",
        "",
        "| network | method | batch | median ms / step | p95 ms | steps | samples/s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in results["training"]:
        lines.append(
            f"| {row['network']} | {row['method']} | {row['batch']} | {row['median_ms']:.1f} | "
            f"{row['p95_ms']:.1f} | {row['n']} | {row['batch'] / row['median_ms'] * 1e3:.0f} |"
        )
    lines += [
        "",
        '## COT coupling overhead on the "cpu" U-Net step (batch 256)',
        "",
        f"Runs alternate between couplings ({cfg['coupling_rounds']} rounds), so load drift "
        "hits both alike.",
        "",
        "| coupling | median ms / step | p95 ms | steps |",
        "|---|---:|---:|---:|",
    ]
    for key, stats in results["coupling_overhead"].items():
        lines.append(f"| {key} | {stats['median_ms']:.1f} | {stats['p95_ms']:.1f} | {stats['n']} |")
    lines += [
        "",
        "COT vs independent: "
        + ", ".join(f"{k} **{v:+.1%}**" for k, v in r["coupling_overhead"].items())
        + " (in a worker the assignment overlaps the optimiser step).",
        "",
        "## Data pipeline (one process)",
        "",
        "| builder | ms / batch | samples/s |",
        "|---|---:|---:|",
    ]
    for row in results["data"]:
        lines.append(f"| {row['builder']} | {row['batch_ms']:.2f} | {row['samples_per_s']:,.0f} |")
    lines += [
        "",
        "COT builder samples/s over the COT training step's samples/s (batch 256): "
        + ", ".join(f"{net} **{x:.1f}x**" for net, x in r["data_over_step"].items())
        + ".",
        "",
        "## Image PCA of the COT conditions (synthetic 96x96x3 uint8 frames)",
        "",
    ]
    pca = results["pca"]
    gib = 1024**3
    lines += [
        "| frames | dataset (uint8) | frames in fit | components | fit s | fit + encode all s |"
        " RSS before | peak RSS | traced peak |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {pca['frames']:,} | {pca['dataset_bytes'] / gib:.2f} GiB | {pca['fit_frames']:,} | "
        f"{pca['components']} | {pca['fit_s']:.1f} | {pca['fit_and_encode_s']:.1f} | "
        f"{pca['rss_before_fit_bytes'] / gib:.2f} GiB | {pca['peak_rss_bytes'] / gib:.2f} GiB | "
        f"{pca['traced_peak_bytes'] / gib:.2f} GiB |",
        "",
        "`CotAgent.condition_features` (randomised-SVD PCA on a frame subsample, then every "
        "frame encoded in blocks of 1024), in a fresh subprocess with one BLAS thread. Peak "
        "RSS (`VmHWM`) is the whole process: Python, torch, the uint8 dataset itself; the "
        "traced peak is what the encoding allocated through numpy (tracemalloc).",
        "",
    ]
    return lines
