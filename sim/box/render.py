"""Headless renderer: a settled scene to an RGB ``uint8 (H, W, 3)`` image with numpy only.

What an observation shows (front view, like the paper's Unity scenes): a textured wall,
a wooden table across the lower part, four textured boxes with a lighter top bevel,
soft shadows cast away from the light, and per-image lighting: global brightness, a
colour temperature tint and a directional brightness gradient, plus sensor noise.

How hard the boxes are to tell apart is one number, ``distinctness`` in [0, 1]: the box
colours are pulled towards their common mean and the texture contrast shrinks as it
falls. The image is rendered at ``supersample`` x the output size and box-filtered down,
so edges are anti-aliased and sub-pixel jitter is visible.
"""

from __future__ import annotations

import functools

import numpy as np

from configs.schema import SimConfig
from sim.box.world import SettledScene
from sim.lighting import sample_lighting

# Visible window of the world (cell pitch = 1, table top at y = 0).
X_MIN, X_MAX = -1.6, 1.6
Y_MIN, Y_MAX = -0.7, 2.5

# Box materials of the "hard" task: wood, brick, sand, slate (RGB in [0, 1]). Earthy
# tones, but each pair differs in hue, not only in brightness: with the first palette
# (wood 0.60/0.42/0.24, brick 0.64/0.30/0.22) every latent confusion of the MM was a
# wood/brick swap under the lighting variation (docs/calibration.md, probe 7).
BOX_COLOURS = np.array(
    [
        [0.66, 0.50, 0.24],  # wood: golden brown
        [0.70, 0.24, 0.18],  # brick: red
        [0.86, 0.78, 0.56],  # sand: pale yellow
        [0.36, 0.44, 0.58],  # slate: blue-grey
    ]
)
WALL_COLOUR = np.array([0.70, 0.76, 0.80])
TABLE_COLOUR = np.array([0.52, 0.36, 0.22])


def box_colours(distinctness: float) -> np.ndarray:
    """The four box colours, pulled towards their mean below 1, pushed apart above 1."""
    mean = BOX_COLOURS.mean(axis=0)
    return np.clip(mean + distinctness * (BOX_COLOURS - mean), 0.0, 1.0)


def _texture(box_id: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Material pattern in [-1, 1] at box-local coordinates (u, v) in [-0.5, 0.5]."""
    if box_id == 0:  # wood: wavy vertical grain
        return np.sin(2 * np.pi * (5.0 * u + 0.35 * np.sin(6.0 * v)))
    if box_id == 1:  # brick: courses with mortar joints, staggered
        row = np.floor((v + 0.5) * 4.0)
        shift = 0.25 * (row % 2)
        joint_v = np.abs(((v + 0.5) * 4.0) % 1.0 - 0.5) > 0.38
        joint_u = np.abs(((u + 0.5 + shift) * 2.0) % 1.0 - 0.5) > 0.42
        return np.where(joint_v | joint_u, -1.0, 0.35)
    if box_id == 2:  # sand: fine speckle (a fixed hash of the position)
        h = np.sin(127.1 * np.round(u * 24) + 311.7 * np.round(v * 24)) * 43758.5453
        return 2.0 * (h - np.floor(h)) - 1.0
    # slate: diagonal bands
    return np.sign(np.sin(2 * np.pi * 3.0 * (u + v)))


@functools.lru_cache(maxsize=8)
def _canvas(n: int) -> tuple[np.ndarray, ...]:
    """Pixel-centre coordinates and the static background (wall and table) of an n x n image."""
    xs = X_MIN + (np.arange(n) + 0.5) * (X_MAX - X_MIN) / n
    ys = Y_MAX - (np.arange(n) + 0.5) * (Y_MAX - Y_MIN) / n
    X, Y = np.meshgrid(xs, ys)  # (n, n) world coordinates of the pixel centres
    img = np.empty((n, n, 3))
    wall = 1.0 + 0.03 * np.sin(9.0 * X + 4.0 * np.sin(5.0 * Y)) + 0.02 * np.sin(23.0 * Y)
    img[:] = WALL_COLOUR * wall[..., None]
    grain = 1.0 + 0.08 * np.sin(2 * np.pi * (7.0 * Y + 0.6 * np.sin(1.7 * X)))
    table = Y < 0.0
    top_face = table & (Y > -0.18)  # the lit top face of the table, seen in perspective
    img[table] = TABLE_COLOUR * grain[table][:, None] * 0.8
    img[top_face] = TABLE_COLOUR * grain[top_face][:, None] * 1.1
    ax = (X - X_MIN) / (X_MAX - X_MIN)  # 0 at the left edge, 1 at the right
    ay = (Y - Y_MIN) / (Y_MAX - Y_MIN)  # 0 at the bottom, 1 at the top
    out = (xs, ys, X, Y, img.astype(np.float32), ax.astype(np.float32), ay.astype(np.float32))
    for a in out:
        a.setflags(write=False)
    return out


def _window(xs: np.ndarray, ys: np.ndarray, cx: float, cy: float, r: float):
    """Index slices of the pixels within ``r`` of (cx, cy) (a square window), or None."""
    cols = np.nonzero(np.abs(xs - cx) < r)[0]
    rows = np.nonzero(np.abs(ys - cy) < r)[0]
    if cols.size == 0 or rows.size == 0:
        return None
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def render_scene(scene: SettledScene, rng: np.random.Generator, cfg: SimConfig) -> np.ndarray:
    """Render a settled scene with random lighting and sensor noise.

    Args:
        scene: box positions and angles from :func:`sim.box.world.settle_state`.
        rng: source of the lighting and the sensor noise.
        cfg: image size and appearance.

    Returns:
        ``uint8`` array of shape (H, W, 3).
    """
    light = sample_lighting(rng, cfg)
    xs, ys, X, Y, background, ax, ay = _canvas(cfg.image_size * cfg.supersample)
    img = background.copy()

    # --- soft shadows, cast away from the light onto wall and table
    half = cfg.box_size / 2
    dx, dy = -0.12 * np.cos(light.angle), -0.05
    for cx, cy in scene.positions:
        sl = _window(xs, ys, cx + dx, cy + dy, half + 0.25)
        if sl is None:
            continue
        dist = np.maximum(np.abs(X[sl] - (cx + dx)) - half, np.abs(Y[sl] - (cy + dy)) - half)
        img[sl] *= (1.0 - light.shadow / (1.0 + np.exp(dist / 0.04)))[..., None]

    # --- boxes: textured faces, lighter top bevel, darker sides
    colours = box_colours(cfg.distinctness)
    contrast = 0.05 + 0.15 * min(cfg.distinctness, 1.5)
    for box_id, (cx, cy), angle in zip(scene.box_ids, scene.positions, scene.angles):
        sl = _window(xs, ys, cx, cy, half * 1.5)  # holds the box at any small tilt
        if sl is None:
            continue
        c, s = np.cos(-angle), np.sin(-angle)
        px, py = X[sl] - cx, Y[sl] - cy
        u = (c * px - s * py) / cfg.box_size  # box-local coordinates in [-0.5, 0.5]
        v = (s * px + c * py) / cfg.box_size
        inside = (np.abs(u) < 0.5) & (np.abs(v) < 0.5)
        face = 1.0 + contrast * _texture(int(box_id), u, v)
        face = np.where(v > 0.38, face * 1.18, face)  # top face seen in slight perspective
        face = np.where(np.abs(u) > 0.44, face * 0.85, face)  # side edges
        patch = img[sl]
        patch[inside] = colours[box_id] * face[inside][:, None]

    # --- lighting: brightness, colour temperature, directional gradient
    t = light.temperature
    tint = np.array([1.0 + t, 1.0 + 0.2 * t, 1.0 - t])
    ramp = light.brightness * (1.0 + light.gradient * (0.5 - np.cos(light.angle) * ax - 0.3 * ay))
    img *= ramp[..., None] * tint.astype(np.float32)

    # --- down-sample (box filter), sensor noise, quantise
    k = cfg.supersample
    size = cfg.image_size
    img = img.reshape(size, k, size, k, 3).sum(axis=(1, 3)) / (k * k)
    img += rng.normal(0.0, cfg.noise_std, img.shape).astype(np.float32)
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
