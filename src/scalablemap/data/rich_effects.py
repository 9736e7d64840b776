"""Scene styles and effect families of `scalablemap synth --scene-style`, their random stream, the lighting and the
sensor effects (per-camera image post-processing).

Styles:
- ``clean``: the original synthetic world (the default; its bytes do not change).
- ``rich``: the clean scene plus the chosen effect families (all five unless ``--effects`` names a subset).
- ``distractors``: the clean scene with its dividers removed (no divider paint, no divider ground truth) and
  distractor markings painted instead; crossings and boundaries stay, in the paint and in the ground truth.

Effect families (``--effects traffic,shadows,distractors,surfaces,sensor``):
- ``traffic``: cars, trucks and buses in lanes and at kerbs, pedestrians, barriers, cones, poles and trees;
- ``shadows``: a sun direction, cast shadows on the ground, sunny / overcast / dusk exposure;
- ``distractors``: paint that is not a map element (arrows, stop lines, text, hatching, parking bays, ghost lines);
- ``surfaces``: patched and cracked asphalt, kerb faces, grass verges, facades with windows;
- ``sensor``: noise, motion blur, vignetting, per-camera exposure and white balance, JPEG quality.

Every effect family draws from its own stream, ``numpy.random.default_rng([seed, index, attempt, RICH_STREAM, k])``
(`effect_streams`), never from the sample's main stream, so the ground truth and the clean parts of a rich sample
are the clean sample's.
Frame: nuScenes ego frame (x forward, y left, z up, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

STYLES = ("clean", "rich", "distractors")
EFFECTS = ("traffic", "shadows", "distractors", "surfaces", "sensor")
RICH_STREAM = 0x52494348  # "RICH": the effects' stream id, appended to the sample's seed words
LIGHTING = ("sunny", "overcast", "dusk")


class EffectsError(ValueError):
    """A --scene-style / --effects combination that cannot be used; the message names the option and the fix."""


def parse_effects(text: str | None) -> tuple[str, ...] | None:
    """``"traffic,shadows"`` -> ("traffic", "shadows") in EFFECTS order; None for None; EffectsError otherwise."""
    if text is None:
        return None
    names = [t.strip() for t in str(text).split(",")]
    if not all(names):
        raise EffectsError(f"--effects {text!r}: empty name; give a comma-separated subset of {','.join(EFFECTS)}")
    bad = [n for n in names if n not in EFFECTS]
    if bad:
        raise EffectsError(f"--effects: unknown effect {bad[0]!r}; choose from {','.join(EFFECTS)}")
    return tuple(e for e in EFFECTS if e in names)


def resolve_effects(style: str, effects: tuple[str, ...] | None) -> tuple[str, ...]:
    """The effect families a style renders: clean none, rich all (or the subset), distractors its paint (plus the
    subset, which must then include distractors)."""
    if style not in STYLES:
        raise EffectsError(f"--scene-style {style!r}: choose one of {', '.join(STYLES)}")
    if style == "clean":
        if effects:
            raise EffectsError("--effects needs --scene-style rich or distractors (the clean style has no effects)")
        return ()
    if style == "rich":
        return EFFECTS if effects is None else effects
    if effects is not None and "distractors" not in effects:
        raise EffectsError("--scene-style distractors paints distractor markings: --effects must include distractors")
    return ("distractors",) if effects is None else effects


def effect_streams(words) -> dict[str, np.random.Generator]:
    """One generator per effect family from a frame's seed words (a synth sample: [seed, index, attempt]), apart
    from the frame's main stream; each family's draws do not depend on which other families are on (a
    traffic-only frame has the rich frame's traffic)."""
    return {e: np.random.default_rng([*map(int, words), RICH_STREAM, k]) for k, e in enumerate(EFFECTS)}


# ---------------------------------------------------------------- lighting


@dataclass
class Lighting:
    """Sun and exposure of one frame. `sun` is the unit vector towards the sun (ego frame, z up)."""

    mode: str
    sun: np.ndarray
    shadow: float  # darkening of the ground in full shadow (0 = none)
    ambient: float  # face shading = ambient + diffuse * max(0, n . sun)
    diffuse: float
    tint: np.ndarray  # RGB gain of the whole frame
    sky: np.ndarray | None  # sky colour override (overcast grey, dusk orange); None keeps the palette's


def draw_lighting(fx: np.random.Generator, enabled: bool) -> Lighting:
    """Sunny, overcast or dusk; without the shadows effect the clean style's light (no cast shadows)."""
    if not enabled:
        return Lighting("clean", np.array([0.3, 0.3, 0.9]), 0.0, 0.45, 0.55, np.ones(3), None)
    mode = str(fx.choice(LIGHTING, p=[0.55, 0.25, 0.2]))
    az = float(fx.uniform(-math.pi, math.pi))
    elev = math.radians(float(fx.uniform(25, 65) if mode != "dusk" else fx.uniform(9, 18)))
    sun = np.array([math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), math.sin(elev)])
    if mode == "sunny":
        return Lighting(mode, sun, float(fx.uniform(0.4, 0.6)), 0.4, 0.6, fx.uniform(0.97, 1.05, 3), None)
    if mode == "overcast":
        grey = float(fx.uniform(150, 200))
        return Lighting(mode, sun, float(fx.uniform(0.08, 0.15)), 0.7, 0.25, np.full(3, fx.uniform(0.78, 0.92)),
                        np.array([grey, grey, grey * 1.03]))  # fmt: skip
    tint = np.array([1.0, 0.86, 0.7]) * float(fx.uniform(0.6, 0.8))
    return Lighting(mode, sun, float(fx.uniform(0.35, 0.5)), 0.35, 0.6, tint,
                    np.array([fx.uniform(210, 245), fx.uniform(140, 175), fx.uniform(100, 130)]))  # fmt: skip


def apply_lighting(look: dict, light: Lighting) -> dict:
    """A copy of a synth palette under `light` (colours tinted, sky replaced, face-shading sun set)."""
    out = dict(look)
    out["pal"] = (look["pal"] * light.tint).astype(np.float32)
    if light.sky is not None:  # overcast: a flat grey; dusk: warm at the horizon, blue-violet above
        top = light.sky * 0.9 if light.mode == "overcast" else np.array([70.0, 80.0, 130.0])
        out["sky_top"] = (top * light.tint).astype(np.float32)
        out["sky_low"] = (light.sky * light.tint).astype(np.float32)
        out["skyline_color"] = (look["skyline_color"] * light.tint).astype(np.float32)
    out["sun"] = light.sun
    out["gain"] = look["gain"] * float(light.tint.mean())
    return out


# ---------------------------------------------------------------- sensor effects


@dataclass
class SensorLook:
    """One camera's sensor: exposure, white balance, vignetting, blur, noise and JPEG quality."""

    exposure: float
    white_balance: np.ndarray
    vignette: float
    blur: tuple[int, int] | None  # (dx, dy) pixels of motion during the exposure
    noise: float
    jpeg_quality: int


def draw_sensor(fx: np.random.Generator, n_cameras: int) -> list[SensorLook]:
    """Per-camera sensor settings (the six cameras of a car differ in exposure and white balance)."""
    base = float(fx.uniform(0.9, 1.1))
    out = []
    for _ in range(n_cameras):
        blur = None
        if fx.random() < 0.4:
            length = float(fx.uniform(1.5, 5.0))
            ang = float(fx.normal(0, 0.3))
            blur = (int(round(length * math.cos(ang))), int(round(length * math.sin(ang))))
        out.append(
            SensorLook(
                exposure=base * float(fx.uniform(0.85, 1.15)),
                white_balance=fx.uniform(0.93, 1.07, 3),
                vignette=float(fx.uniform(0.1, 0.4)),
                blur=blur,
                noise=float(fx.uniform(1.0, 4.0)),
                jpeg_quality=int(fx.integers(55, 93)),
            )
        )
    return out


BLUR_WIDTH = 1600  # image width the motion-blur lengths are drawn for


def sensor_for_width(sensor: SensorLook, width: int) -> SensorLook:
    """The camera's sensor for an image `width` pixels wide: the blur (drawn for a 1600-wide image) scaled, so
    a render at training resolution blurs as much of the scene as the 1600x900 render shrunk to it."""
    if sensor.blur is None or width == BLUR_WIDTH:
        return sensor
    return replace(sensor, blur=tuple(int(round(d * width / BLUR_WIDTH)) for d in sensor.blur))


@lru_cache(maxsize=4)
def _radius2(H: int, W: int) -> np.ndarray:
    """(H, W) squared distance from the image centre in half-widths (read-only, shared by every camera)."""
    u = (np.arange(W, dtype=np.float32) - W / 2) / (W / 2)
    v = (np.arange(H, dtype=np.float32) - H / 2) / (W / 2)
    r2 = u[None, :] ** 2 + v[:, None] ** 2
    r2.setflags(write=False)
    return r2


def _vignette(H: int, W: int, k: float) -> np.ndarray:
    return 1.0 - np.float32(k * 0.5) * _radius2(H, W)


def _motion_blur(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """Mean of the image shifted along (dx, dy) in unit steps (edges repeat)."""
    steps = max(abs(dx), abs(dy))
    if steps == 0:
        return img
    H, W = img.shape[:2]
    px, py = abs(dx), abs(dy)
    pad = np.pad(img, ((py, py), (px, px), (0, 0)), mode="edge")
    acc = img.copy()
    for k in range(1, steps + 1):
        sx, sy = int(round(dx * k / steps)), int(round(dy * k / steps))
        acc += pad[py + sy : py + sy + H, px + sx : px + sx + W]
    acc *= np.float32(1.0 / (steps + 1))
    return acc


def apply_sensor(img: np.ndarray, sensor: SensorLook, noise_tile: np.ndarray, fx) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 image with the camera's blur, exposure, white balance, vignetting and noise."""
    H, W = img.shape[:2]
    out = img.astype(np.float32)
    if sensor.blur is not None:
        out = _motion_blur(out, *sensor.blur)
    gain = (sensor.exposure * sensor.white_balance).astype(np.float32)
    out *= _vignette(H, W, sensor.vignette)[..., None] * gain
    th, tw = noise_tile.shape[:2]
    if H <= th and W <= tw:
        oy, ox = int(fx.integers(0, th - H + 1)), int(fx.integers(0, tw - W + 1))
        out += noise_tile[oy : oy + H, ox : ox + W] * np.float32(sensor.noise / 3.0)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)


__all__ = [
    "EFFECTS",
    "LIGHTING",
    "RICH_STREAM",
    "STYLES",
    "EffectsError",
    "Lighting",
    "SensorLook",
    "apply_lighting",
    "apply_sensor",
    "draw_lighting",
    "draw_sensor",
    "effect_streams",
    "parse_effects",
    "resolve_effects",
    "sensor_for_width",
]
