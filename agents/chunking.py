"""The chunk-alignment rule, the one place it is written.

A chunk of ``horizon`` action rows is predicted from the window of the last ``n_obs_steps``
observations, as in Diffusion Policy: row ``n_obs_steps - 1`` is the action for the step the
window ends at, earlier rows re-predict the window's past steps, later rows the future. A
policy executes ``n_action_steps`` rows from there, so it may execute at most
``horizon - n_obs_steps + 1``. Training windows (`agents.data`), `predict` on raw env
observations and ``cot_gym``'s ``ActionChunk`` wrapper all take their rows from here.
"""

from __future__ import annotations

import numpy as np


def current_row(n_obs_steps: int) -> int:
    """The chunk row of the action for the step the observation window ends at."""
    return n_obs_steps - 1


def max_action_steps(horizon: int, n_obs_steps: int) -> int:
    """How many rows a chunk holds from the current step on."""
    return horizon - current_row(n_obs_steps)


def executed_rows(chunk: np.ndarray, n_obs_steps: int, n_action_steps: int) -> np.ndarray:
    """The ``(n_action_steps, ...)`` rows of ``chunk`` executed from the current step on."""
    first = current_row(n_obs_steps)
    return chunk[first : first + n_action_steps]


def check_chunk_layout(horizon: int, n_obs_steps: int, n_action_steps: int) -> None:
    """Raise ``ValueError`` unless the window and the executed rows fit in a chunk."""
    if n_obs_steps > horizon:
        raise ValueError(
            f"n_obs_steps ({n_obs_steps}) must be <= horizon ({horizon}): row "
            "n_obs_steps - 1 of a chunk is the action for the current step"
        )
    limit = max_action_steps(horizon, n_obs_steps)
    if n_action_steps > limit:
        raise ValueError(
            f"n_action_steps={n_action_steps} exceeds horizon - n_obs_steps + 1 = {limit}: a "
            f"chunk predicted at step t covers only rows n_obs_steps-1 .. horizon-1 from t on"
        )
