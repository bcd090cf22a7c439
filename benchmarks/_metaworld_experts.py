"""The Meta-World protocol's expert check: how often each task's scripted expert succeeds,
and so whether (and from how many expert episodes) a task gets its demos.

The check runs the expert (`cot_gym.experts.metaworld.MetaWorldExpert`, Meta-World's own
scripted policy) on reset seeds 0 .. tries - 1, as a demo collection over the same seeds
would, and keeps which seeds succeeded. A task needing ``n`` demos is then collected on
seeds 0 .. k - 1 where seed k - 1 is its ``n``-th success: the collection drops the
failures and keeps exactly ``n`` demos.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from _common import describe_machine, write_json
from experts import run_expert

#: Expert tries per demo asked for: a task whose expert has fewer than ``demos`` successes in
#: ``TRIES_PER_DEMO * demos`` tries is left out of its group.
TRIES_PER_DEMO = 4


def check_experts(tries: dict[str, int], path: Path) -> dict[str, dict[str, Any]]:
    """The expert record of every task in ``tries`` (task -> tries), from ``path`` or run.

    A task recorded in ``path`` with at least its tries is not run again; the others are run
    one by one, each written to ``path`` as soon as it is done (a stopped check resumes).
    """
    records: dict[str, dict[str, Any]] = (
        json.loads(path.read_text())["tasks"] if path.exists() else {}
    )
    for task, n in tries.items():
        if records.get(task, {}).get("episodes", 0) >= n:
            continue
        start = time.process_time()
        row = run_expert(task, range(n))
        row["cpu_s"] = time.process_time() - start
        records[task] = row
        print(
            f"expert {task}: {len(row['success_seeds'])} of {n} successes "
            f"({row['cpu_s']:.0f} CPU s)",
            flush=True,
        )
        write_json(
            path,
            {
                "machine": describe_machine(),
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "tasks": records,
            },
        )
    return {task: records[task] for task in tries}


def episodes_for(record: dict[str, Any], demos: int) -> int | None:
    """Expert episodes (seeds 0 ..) whose successful ones are exactly ``demos`` demos; None
    when the expert's record holds fewer successes within its tries."""
    seeds = record["success_seeds"][:demos]
    tries = TRIES_PER_DEMO * demos
    if len(seeds) < demos or seeds[-1] >= tries:
        return None
    return seeds[-1] + 1


def success_within(record: dict[str, Any], demos: int) -> float:
    """The expert's success rate over the ``TRIES_PER_DEMO * demos`` tries the rule counts."""
    tries = TRIES_PER_DEMO * demos
    return sum(s < tries for s in record["success_seeds"]) / tries
