"""The paper's image log: every capture's frame, the pose it was taken at, and what the CNN said.

The flight keeps each capture's tile probabilities, TRUE pose and velocity, believed pose and
sensor-noise key, and its pixels only where asked (``Mission(frames=True)``: a frame per capture
per world would dwarf a large batch). For the few worlds a user looks at, :meth:`Renderer.frames`
takes the kept frames, or renders them again from the poses (the renderer is a pure function of
scene, pose, velocity and key) and classifies them again; ``prob_repro_err`` says how closely that
reproduces the probabilities of the flight (0 for kept frames: nothing was re-done).

:func:`write_image_log` writes one PNG per capture and ``captures.csv``:

    image, t_s, flight (inspection / revisit), fault (re-imaged fault, -1: none),
    true_{x,y,z,qw,qx,qy,qz}, true_v{x,y,z}, noise_key (hex): what re-renders the frame,
    est_{x,y,z,qw,qx,qy,qz}: the pose the drone believed (and reported the crack at),
    {true,est}_rel_{x,y,z}: positions relative to the take-off point, world axes (as the paper
        reports them; the drone takes off level, yawed along world +x, so attitudes need no change),
    crack_prob (max tile), crack_verdict (any tile over localise.threshold), tiles_over,
    crack_frac (true crack coverage of the frame, area fraction), crack_in_view, prob_repro_err.

Poses are written with float32's full precision, so the CSV's values re-render the PNG exactly.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core import programs
from uavjax.mission import hooks
from uavjax.mission.types import Captures, MissionOutput
from uavjax.sensing import camera

CSV_NAME = "captures.csv"
RENDER_BATCH = 8  # captures rendered per call: every world's captures reuse one compiled program
COLUMNS = (
    ["image", "t_s", "flight", "fault"]
    + [f"true_{a}" for a in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    + [f"true_v{a}" for a in "xyz"]
    + ["noise_key"]
    + [f"est_{a}" for a in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    + [f"{w}_rel_{a}" for w in ("true", "est") for a in "xyz"]
    + ["crack_prob", "crack_verdict", "tiles_over", "crack_frac", "crack_in_view", "prob_repro_err"]
)


def world_of(tree: Any, w: int) -> Any:
    """World ``w`` of a batched pytree (host arrays; PRNG keys kept as keys)."""
    return jax.tree_util.tree_map(lambda x: x[w] if np.ndim(x) else x, tree)


def _f32(x) -> str:
    return repr(float(np.float32(x)))


class Renderer:
    """The capture camera and classifier of one config, jitted once: :meth:`frames` re-renders captures."""

    def __init__(self, cfg, model=None):
        self.cfg = cfg
        model = hooks.load_classifier(cfg) if model is None else model
        self.model = model
        self.tile_px = hooks.tile_size(cfg, model)
        see = hooks.make_detector(cfg, model)

        def frames(params, scene, pos_w, quat, vel_w, key_data):
            keys = jax.random.wrap_key_data(key_data)
            return jax.lax.map(lambda a: see(params, scene, *a), (pos_w, quat, vel_w, keys))

        self._frames = programs.Program(frames, f"{cfg!r}|weights={hooks.classifier_digest(model)}", "frames")

    def resolve(self, params_w):
        """``params_w`` with the weights' detection rule in place of the localise sentinels."""
        return hooks.resolve_params(params_w, self.model)

    def _render(self, params_w, scene_w, pos_w, quat, vel_w, key_data):
        """Frames of ``N`` poses in batches of :data:`RENDER_BATCH` (one compiled shape for any ``N``)."""
        n = len(pos_w)
        pad = (-n) % RENDER_BATCH
        args = [np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in (pos_w, quat, vel_w, key_data)]
        outs = [
            self._frames(params_w, scene_w, *(jnp.asarray(a[i : i + RENDER_BATCH]) for a in args))
            for i in range(0, n + pad, RENDER_BATCH)
        ]
        return tuple(np.concatenate([np.asarray(o[j]) for o in outs])[:n] for j in range(3))

    def see_pose(self, params_w, scene_w, pos_w, quat_wxyz, vel_w, key_data):
        """One capture at a TRUE pose (3,), (4,), velocity (3,) and noise key data (a CSV row's):
        ``(image (H, W) float32, crack_cov (H, W), probs (T,))``."""
        one = lambda a, dt: np.asarray([a], dt)  # noqa: E731
        args = (one(pos_w, np.float32), one(quat_wxyz, np.float32), one(vel_w, np.float32), one(key_data, np.uint32))
        return tuple(x[0] for x in self._render(params_w, scene_w, *args))

    def render_pose(self, params_w, scene_w, pos_w, quat_wxyz, vel_w, key_data) -> np.ndarray:
        """One frame ``(H, W)`` float32 at a TRUE pose (:meth:`see_pose`'s image)."""
        return self.see_pose(params_w, scene_w, pos_w, quat_wxyz, vel_w, key_data)[0]

    def frames(self, params_w, caps_w: Captures) -> dict[str, np.ndarray]:
        """Frames of one world's used capture slots (host arrays of that world, as :func:`world_of` gives).

        Returns ``slots (N,)`` (buffer indices), ``image (N, H, W)`` float32 in [0, 1],
        ``crack_cov (N, H, W)``, ``probs (N, T)`` re-classified, ``probs_flight (N, T)``; and
        ``crack_frac (N,)``, the crack's area fraction of each frame.
        A buffer that kept its frames (:attr:`Captures.image_u8`) gives them as the flight saw them
        (``image`` its 8-bit pixels, ``crack_cov`` the covered pixels as 0 / 1, ``probs`` the flight's)
        without rendering.
        """
        slots = np.nonzero(np.asarray(caps_w.mask))[0]
        if caps_w.image_u8 is not None:
            probs = np.asarray(caps_w.probs)[slots]
            return dict(
                slots=slots,
                image=np.asarray(caps_w.image_u8)[slots],
                crack_cov=np.asarray(caps_w.crack_px)[slots].astype(np.float32),
                probs=probs,
                probs_flight=probs,
                crack_frac=np.asarray(caps_w.crack_frac)[slots],
            )
        if len(slots) == 0:
            h, wd = self.cfg.camera.height_px, self.cfg.camera.width_px
            t = np.asarray(caps_w.probs).shape[-1]
            e = np.zeros((0, h, wd), np.float32)
            p = np.zeros((0, t))
            return dict(slots=slots, image=e, crack_cov=e, probs=p, probs_flight=p, crack_frac=np.zeros(0))
        take = lambda a: np.asarray(a)[slots]  # noqa: E731
        img, cov, probs = self._render(
            params_w,
            caps_w.scene,
            take(caps_w.true_pos_w),
            take(caps_w.true_quat),
            take(caps_w.true_vel_w),
            take(caps_w.render_key),
        )
        probs_flight = np.asarray(caps_w.probs)[slots]
        crack_frac = np.mean(cov, axis=(1, 2))
        return dict(
            slots=slots, image=img, crack_cov=cov, probs=probs, probs_flight=probs_flight, crack_frac=crack_frac
        )


def to_png_u8(image: np.ndarray) -> np.ndarray:
    """A [0, 1] grey frame as 8-bit pixels (what the PNG holds); 8-bit pixels (a kept frame) as they are."""
    if np.asarray(image).dtype == np.uint8:
        return np.asarray(image)
    return camera.to_u8(np.asarray(image, np.float32), np)


def capture_rows(cfg, params_w, out: MissionOutput, w: int, renderer: Renderer) -> list[dict[str, Any]]:
    """One world's captures (inspection, then revisit) with their frames: a row per capture.

    Each row holds the CSV's values (:data:`COLUMNS`) and, under ``"_image"`` / ``"_crack_cov"``
    / ``"_probs"``, the frame, its crack coverage and its tile probabilities.
    """
    home = np.asarray(out.scenes.home_w)[w]
    thr = float(np.asarray(renderer.resolve(params_w).localise.threshold))
    rows: list[dict[str, Any]] = []
    flights = [("inspection", out.caps1), ("revisit", out.caps2)]
    for flight, caps in flights:
        if caps is None:
            continue
        c = world_of(caps, w)
        fr = renderer.frames(params_w, c)
        for j, slot in enumerate(fr["slots"]):
            tp, tq = np.asarray(c.true_pos_w)[slot], np.asarray(c.true_quat)[slot]
            ep, eq = np.asarray(c.est_pos_w)[slot], np.asarray(c.est_quat)[slot]
            probs = fr["probs"][j]
            cov = fr["crack_cov"][j]
            row = dict(
                image=f"capture_{len(rows):04d}.png",
                t_s=_f32(np.asarray(c.t_s)[slot]),
                flight=flight,
                fault=int(np.asarray(c.fault)[slot]),
                noise_key=np.asarray(c.render_key)[slot].astype(">u4").tobytes().hex(),
                crack_prob=f"{float(probs.max()):.6f}",
                crack_verdict=int(probs.max() > thr),
                tiles_over=int(np.sum(probs > thr)),
                crack_frac=f"{float(fr['crack_frac'][j]):.6g}",
                crack_in_view=int(cov.max() > 0),
                prob_repro_err=f"{float(np.max(np.abs(probs - fr['probs_flight'][j]))):.3g}",
            )
            for pre, p, q in (("true", tp, tq), ("est", ep, eq)):
                row.update({f"{pre}_{a}": _f32(v) for a, v in zip("xyz", p, strict=True)})
                row.update({f"{pre}_q{a}": _f32(v) for a, v in zip("wxyz", q, strict=True)})
                row.update({f"{pre}_rel_{a}": _f32(v) for a, v in zip("xyz", p - home, strict=True)})
            row.update({f"true_v{a}": _f32(v) for a, v in zip("xyz", np.asarray(c.true_vel_w)[slot], strict=True)})
            row.update(_image=fr["image"][j], _crack_cov=cov, _probs=probs)
            rows.append(row)
    return rows


def parse_key(hex_key: str) -> np.ndarray:
    """The ``noise_key`` column back to key data (uint32)."""
    return np.frombuffer(bytes.fromhex(hex_key), ">u4").astype(np.uint32)


def write_image_log(outdir: str | Path, rows: list[dict[str, Any]], images: bool = True) -> Path:
    """``captures.csv`` (and with ``images`` one PNG per row) in ``outdir``; returns the CSV's path."""
    import cv2

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / CSV_NAME
    with open(path, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        wr.writeheader()
        for r in rows:
            wr.writerow(r)
            if images:
                cv2.imwrite(str(outdir / r["image"]), to_png_u8(r["_image"]))
    return path


__all__ = [
    "COLUMNS",
    "Renderer",
    "capture_rows",
    "parse_key",
    "to_png_u8",
    "world_of",
    "write_image_log",
]
