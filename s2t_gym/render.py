"""Drawing one window: each agent's history, ground-truth future and prediction.

Colours say the category, line styles the kind of track: solid history ending in a dot,
dashed ground truth, dotted prediction with crosses. Figures are drawn off-screen with
matplotlib's Agg canvas (no display, no pyplot state), so rendering works in any process.
"""

from __future__ import annotations

import numbers

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from s2t_gym.data.scenes import (
    BIG_VEHICLE,
    CYCLIST,
    FUTURE_STEPS,
    OTHERS,
    PEDESTRIAN,
    SMALL_VEHICLE,
    SceneBatch,
)

CATEGORY_STYLE = {
    SMALL_VEHICLE: ("small vehicle", "tab:blue"),
    BIG_VEHICLE: ("big vehicle", "tab:purple"),
    PEDESTRIAN: ("pedestrian", "tab:orange"),
    CYCLIST: ("cyclist", "tab:red"),
    OTHERS: ("others", "tab:gray"),
}
_MARGIN = 5.0  # m of empty road around the drawn tracks


def render_scene(
    scene: SceneBatch,
    prediction: np.ndarray | None = None,
    *,
    title: str | None = None,
    size: tuple[int, int] = (640, 480),
) -> np.ndarray:
    """An RGB image of one window.

    Args:
        scene: a batch of exactly one window.
        prediction: (N, 6, 2) predicted x, y in the scene's centred frame, or None.
        title: text above the plot (the window's sequence and frames are added).
        size: (width, height) in pixels.

    Returns:
        (height, width, 3) uint8.
    """
    if scene.batch_size != 1:
        raise ValueError(f"render_scene: expected a batch of one window, got {scene.batch_size}")
    n = scene.num_agents
    if prediction is not None:
        prediction = np.asarray(prediction, np.float32)
        if prediction.shape != (n, FUTURE_STEPS, 2):
            raise ValueError(
                f"render_scene: prediction: expected shape {(n, FUTURE_STEPS, 2)}, "
                f"got {prediction.shape}"
            )
        if not np.isfinite(prediction[scene.considered[0]]).all():
            raise ValueError("render_scene: prediction: non-finite x, y for an agent to predict")
    width, height = size
    whole = all(isinstance(x, numbers.Integral) and not isinstance(x, bool) for x in size)
    if not (whole and width > 0 and height > 0):
        raise ValueError(f"render_scene: size: expected (width, height) > 0 pixels, got {size}")
    figure = Figure(figsize=(width / 100, height / 100), dpi=100)
    canvas = FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    drawn: list[np.ndarray] = []
    categories = set()
    considered = scene.considered[0]
    for agent in np.flatnonzero(scene.agent_mask[0]):
        category = int(scene.category[0, agent])
        categories.add(category)
        colour = CATEGORY_STYLE.get(category, ("", "black"))[1]
        seen = scene.history_mask[0, agent]
        history = scene.history[0, agent, seen, :2]
        axes.plot(history[:, 0], history[:, 1], "-", color=colour, linewidth=1.5)
        axes.plot(history[-1:, 0], history[-1:, 1], "o", color=colour, markersize=4)
        drawn.append(history)
        truth = scene.future[0, agent, scene.future_mask[0, agent]]
        if truth.size:
            track = np.concatenate([history[-1:], truth])
            axes.plot(track[:, 0], track[:, 1], "--", color=colour, linewidth=1.0)
            drawn.append(truth)
        if prediction is not None and considered[agent]:
            track = np.concatenate([history[-1:], prediction[agent]])
            axes.plot(track[:, 0], track[:, 1], ":x", color=colour, linewidth=1.0, markersize=3)
            drawn.append(prediction[agent])
    if drawn:
        points = np.concatenate(drawn)
        low, high = points.min(axis=0) - _MARGIN, points.max(axis=0) + _MARGIN
        axes.set_xlim(low[0], high[0])
        axes.set_ylim(low[1], high[1])
    axes.set_aspect("equal", adjustable="box")
    axes.set_xlabel("x (m, centred)")
    axes.set_ylabel("y (m, centred)")
    frames = scene.frame_id[0]
    heading = f"{title} · " if title else ""
    axes.set_title(
        f"{heading}{str(scene.source[0]).rsplit('/', 1)[-1]} · frames {frames[0]}..{frames[-1]}",
        fontsize=9,
    )
    handles = [
        Line2D([], [], color=CATEGORY_STYLE[c][1], label=CATEGORY_STYLE[c][0])
        for c in sorted(categories)
        if c in CATEGORY_STYLE
    ]
    handles += [
        Line2D([], [], color="black", linestyle="-", label="history"),
        Line2D([], [], color="black", linestyle="--", label="ground truth"),
    ]
    if prediction is not None:
        handles.append(Line2D([], [], color="black", linestyle=":", marker="x", label="prediction"))
    axes.legend(handles=handles, fontsize=7, loc="upper right")
    figure.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
