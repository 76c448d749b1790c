"""Tune per-world float settings by gradient through the simulator (``uavjax tune``).

The mission's physics, controller, estimator and avoidance are JAX functions of the per-world
settings, so a flight segment's objective has a gradient with respect to any float setting
(``control.pid.kp``, ``estimation.q_accel_mps2_rthz``, ...). Tuning flies the training worlds in
consecutive segments of ``segment_s`` seconds (truncated back-propagation through time): each
segment starts from the state the previous one ended in (no gradient through it), the settings
take one optax step on the gradient averaged over the worlds, and after ``horizon_s`` seconds
every world starts again from take-off. The camera is off (the objectives do not look at images).

    knobs z (K,) --from_z--> values (K,) --broadcast--> params (W, ...)
         |                                                     |
         |      state_k (W, ...) --segment rollout (scan)--> trajectory (W, T, ...) --> loss_w (W,)
         +<------------- grad of mean_w loss_w  (optax: clip, adam) <------------------------+

Objectives (per world, over the segment's valid record ticks, 10 Hz):

- ``control``: ``w_track * mean(d_route^2) + w_lag * mean(|p - target|) + w_clear * mean(pen)``:
  the true position's squared distance to the planned route polyline (m^2), its distance to
  the waypoint being flown to (m; the follower moves on when it is reached, so a shorter lag is a
  faster route: the time term), and a smooth clearance penalty ``tau * softplus((c_safe - c) / tau)``
  on the hull's distance ``c`` to the building and obstacles (m).
- ``estimate``: ``mean(|p_est - p|^2)`` (m^2), the estimate's squared position error.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from uavjax.core import geometry
from uavjax.core.config import ConfigError
from uavjax.experiments import results, sweepfile
from uavjax.experiments.sweepfile import Plan
from uavjax.mission import pipeline, sizing
from uavjax.mission.hooks import to_waypoints
from uavjax.mission.sizing import set_path
from uavjax.sim import loop

OBJECTIVES = ("control", "estimate")


@dataclasses.dataclass(frozen=True)
class Knob:
    """One tuned setting: a per-world float by dotted path, with bounds; optimised in log space when ``lo > 0``."""

    path: str
    lo: float
    hi: float

    @property
    def log(self) -> bool:
        return self.lo > 0

    def to_z(self, x):
        """Value -> optimiser coordinate (log for positive bounds)."""
        return jnp.log(x) if self.log else jnp.asarray(x)

    def from_z(self, z):
        """Optimiser coordinate -> value."""
        return jnp.exp(z) if self.log else z

    def clip_z(self, z):
        """``z`` projected onto the bounds."""
        return jnp.clip(z, self.to_z(self.lo), self.to_z(self.hi))


def get_path(tree, path: str):
    """The leaf of a config tree at dotted ``path``."""
    for name in path.split("."):
        tree = getattr(tree, name)
    return tree


def with_values(params, knobs: Sequence[Knob], values) -> Any:
    """``params`` (per-world tree, ``(W,)`` leaves) with every knob's leaf set to ``values (K,)`` or ``(W, K)``."""
    values = jnp.asarray(values)
    for k, knob in enumerate(knobs):
        leaf = get_path(params, knob.path)
        v = values[..., k]
        params = set_path(params, knob.path, jnp.broadcast_to(v, jnp.shape(leaf)).astype(jnp.asarray(leaf).dtype))
    return params


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the ``control`` objective's terms and the clearance penalty's shape."""

    track: float = 1.0  # per m^2 of squared distance to the route
    lag: float = 0.1  # per m of distance to the waypoint flown to
    clear: float = 10.0  # per m of clearance penalty
    clear_safe_m: float = 1.0  # hull clearance below which the penalty grows
    clear_tau_m: float = 0.1  # softness of the penalty


def route_distance_sq(pos_w, route_w, route_mask):
    """Squared distance (m^2) from points ``pos_w (T, 3)`` to the polyline ``route_w (N, 3)`` (``route_mask (N,)``)."""
    a, b = route_w[:-1], route_w[1:]
    ok = route_mask[1:]
    ab = b - a
    ap = pos_w[:, None] - a[None]  # (T, N-1, 3)
    t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
    off = ap - t[..., None] * ab
    d2 = jnp.where(ok[None], jnp.sum(off * off, -1), jnp.inf)
    return jnp.min(d2, axis=1)


def objective_terms(kind: str, w: Weights, traj, wps, clearance_m) -> dict[str, jax.Array]:
    """One world's objective and its parts over a segment's record: every value ``()``.

    ``traj``: the world's :class:`~uavjax.sim.types.Trajectory` rows ``(T, ...)``; ``wps`` its
    waypoints; ``clearance_m (T,)`` the hull's clearance at the recorded positions.
    """
    valid = traj.valid.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(valid), 1.0)
    mean = lambda x: jnp.sum(valid * x) / n  # noqa: E731
    if kind == "estimate":
        err2 = jnp.sum((traj.est_pos_w - traj.pos_w) ** 2, -1)
        return dict(loss=mean(err2), est_err_ms_m2=mean(err2), n=jnp.sum(valid), _targets=jnp.sum(traj.target_w))
    # Equal in two flights iff (almost surely) they flew to the same waypoints at every record tick:
    # where they did not, a waypoint switch moved between them (a jump no derivative sees).
    targets = jnp.sum(valid[:, None] * traj.target_w)
    d2 = route_distance_sq(traj.pos_w, wps.pos_w, wps.mask)
    lag = geometry.safe_norm(traj.pos_w - traj.target_w)
    pen = w.clear_tau_m * jax.nn.softplus((w.clear_safe_m - clearance_m) / w.clear_tau_m)
    loss = w.track * mean(d2) + w.lag * mean(lag) + w.clear * mean(pen)
    return dict(
        loss=loss,
        route_ms_m2=mean(d2),
        lag_m=mean(lag),
        clear_pen_m=mean(pen),
        clear_min_m=jnp.min(jnp.where(traj.valid, clearance_m, jnp.inf)),
        n=jnp.sum(valid),
        _targets=targets,
    )


class Segments:
    """Compiled segment flights of one config: the objective and its gradient, ``segment_s`` at a time.

    Built on a batch of worlds (its routes and start states come from the mission's own planning
    and preparation stages); :meth:`loss_and_grad` and :meth:`loss` take the knob coordinates and a
    start state and return the next state, so a caller chains segments.
    """

    def __init__(self, cfg, knobs: Sequence[Knob], kind: str, weights: Weights, segment_s: float):
        if kind not in OBJECTIVES:
            raise ConfigError(f"tune.objective must be one of {OBJECTIVES}, got {kind!r}")
        n_slow = segment_s * cfg.sim.slow_hz
        if n_slow < 1 or abs(n_slow - round(n_slow)) > 1e-6:
            raise ConfigError(
                f"tune.segment_s = {segment_s:g} must be a whole number of camera ticks "
                f"(sim.slow_hz = {cfg.sim.slow_hz:g})"
            )
        if cfg.sim.physics != "analytic":
            # MJX's constraint solver iterates in a while loop, which reverse mode cannot differentiate.
            raise ConfigError('tuning flies the analytic body: set sim.physics = "analytic" in the tune file')
        self.cfg, self.knobs, self.kind, self.weights = cfg, tuple(knobs), kind, weights
        self.n_slow = int(round(n_slow))
        self.segment_s = self.n_slow / cfg.sim.slow_hz
        self.mission = pipeline.Mission(cfg)
        # The camera's slow hook renders and classifies; no objective here looks at images.
        self.hooks = dataclasses.replace(self.mission.hooks, slow=None)
        self._rollout = None
        self._grad = self._value = None

    def start(self, params, scenes, keys):
        """Routes, worlds and the take-off states of a batch: ``(worlds, waypoints, state0, params)``.

        Routes that do not fit the config's buffers are refused (``sizing.check_routes``: the file
        must set ``route.max_laps`` / ``route.max_waypoints`` for big buildings; tuning does not size).
        """
        m = self.mission
        params = m.resolve(params)
        routes, scenes, movers = m._plan(params, scenes, keys)
        sizing.check_routes(routes)
        worlds = loop.build_worlds(self.cfg, scenes)
        state0 = m._prepare(params, scenes, keys, routes, movers, worlds.mx_single)
        wps = to_waypoints(routes)
        wps, state0 = loop._like_batch((wps, state0), wps.mask)
        if self._rollout is None:
            nb, nc = self.cfg.scene.n_obstacle_boxes, self.cfg.scene.n_obstacle_cyls
            rollout = loop.make_rollout(
                self.cfg, *worlds.ids, hooks=self.hooks, mx_axes=worlds.in_axes, n_slow=self.n_slow
            )
            one = jax.vmap(lambda mx, p: loop.clearance_m(mx, p, 3 + nb, nc), in_axes=(None, 0))
            clear = jax.vmap(one, in_axes=(worlds.in_axes, 0))
            self._rollout = rollout
            terms = jax.vmap(partial_terms(self.kind, self.weights))

            def seg(z_w, mx, params, wps, state):
                p = with_values(params, self.knobs, self._values(z_w))
                s1, tr = rollout(mx, p, wps, state)
                parts = terms(tr, wps, clear(mx, tr.pos_w))
                return jnp.sum(parts["loss"]), (parts, s1)

            self._grad = jax.jit(jax.value_and_grad(seg, has_aux=True))
            self._value = jax.jit(seg)
        return worlds, wps, state0, params

    def _values(self, z_w):
        return jnp.stack([k.from_z(z_w[..., i]) for i, k in enumerate(self.knobs)], -1)

    def loss_and_grad(self, z_w, worlds, params, wps, state):
        """``(parts (W,) each, grad (W, K), next state)`` of one segment; ``z_w (W, K)`` per-world coordinates.

        The loss is summed over worlds, so ``grad[w]`` is world ``w``'s own gradient.
        """
        (_, (parts, s1)), g = self._grad(z_w, worlds.mx, params, wps, state)
        return parts, g, s1

    def loss(self, z_w, worlds, params, wps, state):
        """``(parts, next state)`` of one segment without the gradient."""
        _, (parts, s1) = self._value(z_w, worlds.mx, params, wps, state)
        return parts, s1


def partial_terms(kind: str, weights: Weights):
    """:func:`objective_terms` for one world ``(traj, wps, clearance_m) -> dict``."""
    return lambda tr, wps, c: objective_terms(kind, weights, tr, wps, c)


# --------------------------------------------------------------------------------------------------
# The tune file


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A parsed tune file: knobs, objective, optimiser settings and the worlds."""

    knobs: tuple[Knob, ...]
    objective: str
    weights: Weights
    segment_s: float
    horizon_s: float
    steps: int
    learning_rate: float
    clip_norm: float
    train: Plan
    heldout: Plan
    grid: dict[str, list[float]]
    source: str = "<mapping>"


def _plan_for(raw: Mapping[str, Any], sweep: Mapping[str, Any], source: str) -> Plan:
    body = {k: v for k, v in raw.items() if k not in ("tune", "sweep")}
    body["sweep"] = dict(sweep)
    return sweepfile.parse_sweep(body, source)


def parse_tune(raw: Mapping[str, Any], source: str = "<mapping>") -> TuneSpec:
    """A tune file's mapping -> :class:`TuneSpec` (the format is in ``sweeps/tune_pid.toml``)."""
    raw = dict(raw)
    t = dict(raw.get("tune") or {})
    if not t.get("params"):
        raise ConfigError(f"{source}: [tune.params] names no setting to tune")
    knobs = []
    for path, bounds in t["params"].items():
        if not (isinstance(bounds, list | tuple) and len(bounds) == 2 and float(bounds[0]) < float(bounds[1])):
            raise ConfigError(f"{source}: tune.params.{path} must be [lo, hi] with lo < hi, got {bounds!r}")
        knobs.append(Knob(path, float(bounds[0]), float(bounds[1])))
    known = {f.name for f in dataclasses.fields(Weights)}
    wt = dict(t.get("weights") or {})
    bad = sorted(set(wt) - known)
    if bad:
        raise ConfigError(f"{source}: unknown tune.weights {bad}; known: {sorted(known)}")
    train = dict(raw.get("sweep") or {})
    train.setdefault("mode", "grid")
    held = dict(t.get("heldout") or {})
    if not held:
        raise ConfigError(f"{source}: [tune.heldout] (seed, buildings, ...) names no held-out worlds")
    held = {**{k: v for k, v in train.items() if k not in ("axes", "reference")}, **held}
    if held.get("seed") == train.get("seed"):
        raise ConfigError(f"{source}: tune.heldout.seed must differ from sweep.seed (the training worlds)")
    spec = TuneSpec(
        knobs=tuple(knobs),
        objective=str(t.get("objective", "control")),
        weights=Weights(**{k: float(v) for k, v in wt.items()}),
        segment_s=float(t.get("segment_s", 10.0)),
        horizon_s=float(t.get("horizon_s", 60.0)),
        steps=int(t.get("steps", 30)),
        learning_rate=float(t.get("learning_rate", 0.05)),
        clip_norm=float(t.get("clip_norm", 1.0)),
        train=_plan_for(raw, {k: v for k, v in train.items() if k not in ("axes", "reference")}, source),
        heldout=_plan_for(raw, held, source),
        grid={k: [float(x) for x in v] for k, v in dict(t.get("grid") or {}).items()},
        source=source,
    )
    for k in spec.knobs:
        leaf = get_path(spec.train.cfg, k.path)
        if not isinstance(leaf, float | int) or isinstance(leaf, bool):
            raise ConfigError(f"{source}: tune.params.{k.path} is not a float setting (got {leaf!r})")
    if spec.objective not in OBJECTIVES:
        raise ConfigError(f"{source}: tune.objective must be one of {OBJECTIVES}, got {spec.objective!r}")
    if spec.horizon_s < spec.segment_s:
        raise ConfigError(f"{source}: tune.horizon_s must be >= tune.segment_s")
    unknown = sorted(set(spec.grid) - {k.path for k in spec.knobs})
    if unknown:
        raise ConfigError(f"{source}: tune.grid axes {unknown} are not tuned parameters")
    return spec


def load_tune(path) -> TuneSpec:
    """Read a tune file (TOML)."""
    import tomllib

    with open(path, "rb") as f:
        return parse_tune(tomllib.load(f), str(path))


# --------------------------------------------------------------------------------------------------
# Tuning, grid search and held-out evaluation


def initial_values(spec: TuneSpec) -> np.ndarray:
    """The knobs' values in the tune file's config (K,)."""
    return np.array([float(get_path(spec.train.cfg, k.path)) for k in spec.knobs])


def _batch(plan: Plan, n_worlds: int | None = None):
    worlds = np.arange(plan.n_worlds if n_worlds is None else min(n_worlds, plan.n_worlds))
    return sweepfile.world_inputs(plan, worlds)


def run_tune(spec: TuneSpec, seg: Segments | None = None, log=print) -> dict[str, Any]:
    """Optimise the knobs on the training worlds; the history and the tuned values.

    Returns a dict: ``values`` (K,) tuned, ``history`` (one row per step: step, segment index,
    loss mean, its parts' means, the values, the gradient's mean and std across worlds), wall
    times and the simulated budget in world-seconds.
    """
    seg = Segments(spec.train.cfg, spec.knobs, spec.objective, spec.weights, spec.segment_s) if seg is None else seg
    params, scenes, keys = _batch(spec.train)
    worlds, wps, state0, params = seg.start(params, scenes, keys)
    n_w = int(scenes.home_w.shape[0])
    z = jnp.array([k.to_z(v) for k, v in zip(spec.knobs, initial_values(spec), strict=True)])
    opt = optax.chain(optax.clip_by_global_norm(spec.clip_norm), optax.adam(spec.learning_rate))
    opt_state = opt.init(z)
    per_epoch = max(1, int(round(spec.horizon_s / seg.segment_s)))
    state = state0
    history = []
    t0 = time.perf_counter()
    t_compile = None
    for step in range(spec.steps):
        k_seg = step % per_epoch
        if k_seg == 0:
            state = state0
        ts = time.perf_counter()
        parts, g_w, state = seg.loss_and_grad(jnp.broadcast_to(z, (n_w, len(spec.knobs))), worlds, params, wps, state)
        g_w = np.asarray(g_w, np.float64)
        if t_compile is None:
            t_compile = time.perf_counter() - ts
        finite = np.all(np.isfinite(g_w), axis=1)
        g = jnp.asarray(np.mean(g_w[finite], 0) if finite.any() else np.zeros(len(spec.knobs)), z.dtype)
        row = dict(step=step, segment=k_seg, worlds_finite=int(finite.sum()))
        row.update({f"{k}_mean": float(np.mean(np.asarray(v))) for k, v in parts.items() if k != "n" and k[0] != "_"})
        for i, knob in enumerate(spec.knobs):
            row[knob.path] = float(knob.from_z(z[i]))
            row[f"grad[{knob.path}]"] = float(g[i])
            row[f"grad_std[{knob.path}]"] = float(np.std(g_w[finite, i])) if finite.any() else math.nan
        history.append(row)
        log(
            f"step {step:3d} seg {k_seg} loss {row['loss_mean']:.4f} "
            + " ".join(f"{k.path}={row[k.path]:.4g}" for k in spec.knobs)
        )
        updates, opt_state = opt.update(g, opt_state, z)
        z = optax.apply_updates(z, updates)
        z = jnp.stack([k.clip_z(z[i]) for i, k in enumerate(spec.knobs)])
    values = np.array([float(k.from_z(z[i])) for i, k in enumerate(spec.knobs)])
    return dict(
        values=values,
        history=history,
        wall_s=time.perf_counter() - t0,
        first_step_s=t_compile,
        budget_world_s=spec.steps * seg.segment_s * n_w,
        n_worlds=n_w,
    )


def evaluate(
    spec: TuneSpec,
    plan: Plan,
    values_list: Sequence[np.ndarray],
    seg: Segments | None = None,
    n_segments: int | None = None,
    n_worlds: int | None = None,
):
    """The objective per world for each value set over ``n_segments`` segments from take-off (default:
    ``horizon_s``), on the plan's first ``n_worlds`` worlds (default: all).

    Returns ``({part: (len(values_list), W)}, simulated world-seconds per value set)``.

    Every value set flies the same worlds with the same noise, so the differences are paired.
    """
    seg = Segments(plan.cfg, spec.knobs, spec.objective, spec.weights, spec.segment_s) if seg is None else seg
    params, scenes, keys = _batch(plan, n_worlds)
    worlds, wps, state0, params = seg.start(params, scenes, keys)
    n_w = int(scenes.home_w.shape[0])
    per_epoch = max(1, int(round(spec.horizon_s / seg.segment_s))) if n_segments is None else int(n_segments)
    out: dict[str, list] = {}
    for values in values_list:
        z = jnp.array([k.to_z(v) for k, v in zip(spec.knobs, values, strict=True)])
        z_w = jnp.broadcast_to(z, (n_w, len(spec.knobs)))
        state = state0
        acc: dict[str, np.ndarray] = {}
        for _ in range(per_epoch):
            parts, state = seg.loss(z_w, worlds, params, wps, state)
            n = np.asarray(parts["n"], np.float64)
            for k, v in parts.items():
                v = np.asarray(v, np.float64)
                if k[0] == "_":
                    continue
                if k == "n":
                    acc["n"] = acc.get("n", 0.0) + v
                elif k == "clear_min_m":
                    acc[k] = np.minimum(acc.get(k, np.inf), v)
                else:  # record-weighted mean over the segments
                    acc[k] = acc.get(k, 0.0) + v * n
        n = np.maximum(acc["n"], 1.0)
        for k, v in acc.items():
            val = v if k in ("n", "clear_min_m") else v / n
            out.setdefault(k, []).append(val)
    return {k: np.stack(v) for k, v in out.items()}, per_epoch * seg.segment_s * n_w


def grid_points(spec: TuneSpec) -> list[np.ndarray]:
    """Every point of the tune file's ``[tune.grid]`` (axes not in it keep the file's value)."""
    base = initial_values(spec)
    axes = [(i, spec.grid[k.path]) for i, k in enumerate(spec.knobs) if k.path in spec.grid]
    points = [base]
    for i, vals in axes:
        points = [np.where(np.arange(len(base)) == i, v, p) for p in points for v in vals]
    return points


def paired_rows(names: Sequence[str], parts: Mapping[str, np.ndarray], ci: float = 0.95) -> list[dict[str, Any]]:
    """Per value set: each part's mean over worlds, and the first set's paired difference to it with a
    bootstrap CI (``parts[k]`` is ``(len(names), W)``, as :func:`evaluate` returns)."""
    rows = []
    rng = np.random.default_rng(0)
    for i, name in enumerate(names):
        row: dict[str, Any] = {"values": name}
        for k, v in parts.items():
            if k == "n":
                continue
            row[k] = float(np.mean(v[i]))
            if i:
                d = v[0] - v[i]
                lo, hi = results.bootstrap_ci(d, np.mean, 2000, ci, rng)
                row[f"{k}_diff"] = float(np.mean(d))
                row[f"{k}_diff_lo"], row[f"{k}_diff_hi"] = lo, hi
        rows.append(row)
    return rows


def toml_fragment(knobs: Sequence[Knob], values: np.ndarray, comment: str = "") -> str:
    """The tuned values as a TOML fragment any sweep or tune file can start from."""
    sections: dict[str, list[str]] = {}
    for k, v in zip(knobs, values, strict=True):
        head, _, name = k.path.rpartition(".")
        sections.setdefault(head, []).append(f"{name} = {float(v)!r}")
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    for head, items in sections.items():
        lines += ["", f"[{head}]", *items]
    return "\n".join(lines).lstrip("\n") + "\n"


def curve_png(history: Sequence[Mapping[str, Any]], knobs: Sequence[Knob], path) -> None:
    """The objective per step (coloured by segment of the horizon) and each knob's value per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    step = np.array([h["step"] for h in history])
    fig, axes = plt.subplots(1 + len(knobs), 1, figsize=(7, 2.2 * (1 + len(knobs))), sharex=True)
    ax = axes[0]
    sc = ax.scatter(step, [h["loss_mean"] for h in history], c=[h["segment"] for h in history], s=12, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="segment of the horizon")
    # One epoch flies the whole horizon once: its mean is the horizon's objective at (nearly) one setting.
    seg_ix = np.array([h["segment"] for h in history])
    starts = np.flatnonzero(seg_ix == 0)
    if len(starts) > 1:
        bounds = np.append(starts, len(history))
        loss = np.array([h["loss_mean"] for h in history])
        mid = [(a + b - 1) / 2 for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        ax.plot(
            mid, [loss[a:b].mean() for a, b in zip(bounds[:-1], bounds[1:], strict=True)], "k.-", label="epoch mean"
        )
        ax.legend(loc="upper right")
    ax.set_ylabel("objective (mean over worlds)")
    for ax, k in zip(axes[1:], knobs, strict=True):
        ax.plot(step, [h[k.path] for h in history])
        ax.set_ylabel(k.path)
    axes[-1].set_xlabel("optimiser step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(spec: TuneSpec, out_dir, seg: Segments | None = None, grid: bool = True, log=print) -> dict[str, Any]:
    """``uavjax tune``: tune on the training worlds, search the grid at the same simulated budget, and
    compare tuned / file's values / best grid point on the held-out worlds. Writes into ``out_dir``:
    tuned.toml, history.csv, curve.png, grid.csv, heldout.csv (per world), report.json, report.md."""
    import pandas as pd

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seg = Segments(spec.train.cfg, spec.knobs, spec.objective, spec.weights, spec.segment_s) if seg is None else seg
    res = run_tune(spec, seg, log=log)
    pd.DataFrame(res["history"]).to_csv(out / "history.csv", index=False)
    curve_png(res["history"], spec.knobs, out / "curve.png")
    spread = gradient_spread(res["history"], spec.knobs)
    base = initial_values(spec)
    names, sets = ["tuned", "file"], [res["values"], base]
    grid_info: dict[str, Any] = {}
    if grid and spec.grid:
        points = grid_points(spec)
        # The same simulated world-seconds as the tuning's forward flights (steps x segment x worlds),
        # spent on whole horizons: every point flies the first n_grid training worlds.
        per_epoch = max(1, int(round(spec.horizon_s / seg.segment_s)))
        n_grid = max(1, int(res["budget_world_s"] // (len(points) * per_epoch * seg.segment_s)))
        t0 = time.perf_counter()
        g_parts, g_budget = evaluate(spec, spec.train, points, seg, n_worlds=n_grid)
        g_loss = g_parts["loss"].mean(1)
        best = int(np.argmin(g_loss))
        rows = [
            dict(zip([k.path for k in spec.knobs], map(float, p), strict=True), loss=float(v))
            for p, v in zip(points, g_loss, strict=True)
        ]
        pd.DataFrame(rows).to_csv(out / "grid.csv", index=False)
        grid_info = dict(
            points=len(points),
            worlds=int(g_parts["loss"].shape[1]),
            budget_world_s=g_budget * len(points),
            wall_s=time.perf_counter() - t0,
            best=dict(zip([k.path for k in spec.knobs], map(float, points[best]), strict=True)),
        )
        names.append("best_grid")
        sets.append(points[best])
    t0 = time.perf_counter()
    h_parts, h_budget = evaluate(spec, spec.heldout, sets, seg)
    held_wall = time.perf_counter() - t0
    per_world = {f"{k}[{n}]": h_parts[k][i] for k in h_parts for i, n in enumerate(names)}
    pd.DataFrame(per_world).to_csv(out / "heldout.csv", index_label="world")
    table = paired_rows(names, h_parts)
    frag = toml_fragment(spec.knobs, res["values"], f"uavjax tune {spec.source} ({spec.objective} objective)")
    (out / "tuned.toml").write_text(frag)
    report = dict(
        source=spec.source,
        objective=spec.objective,
        weights=dataclasses.asdict(spec.weights),
        knobs=[dataclasses.asdict(k) for k in spec.knobs],
        values=dict(
            zip(names, [dict(zip([k.path for k in spec.knobs], map(float, v), strict=True)) for v in sets], strict=True)
        ),
        tune=dict(
            steps=spec.steps,
            segment_s=seg.segment_s,
            horizon_s=spec.horizon_s,
            worlds=res["n_worlds"],
            budget_world_s=res["budget_world_s"],
            wall_s=res["wall_s"],
            first_step_s=res["first_step_s"],
        ),
        gradient_spread=spread,
        grid=grid_info,
        heldout=dict(worlds=int(h_parts["loss"].shape[1]), wall_s=held_wall, table=table),
        device=str(jax.devices()[0]),
    )
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(report_markdown(report))
    return report


def gradient_spread(history: Sequence[Mapping[str, Any]], knobs: Sequence[Knob]) -> dict[str, dict[str, float]]:
    """Per knob, over the steps: the median |gradient| (mean over worlds), the median std of the
    per-world gradients, and the median of their ratio |mean| / (std / sqrt(worlds)) (the mean's
    signal-to-noise ratio)."""
    out = {}
    for k in knobs:
        g = np.array([h[f"grad[{k.path}]"] for h in history])
        sd = np.array([h[f"grad_std[{k.path}]"] for h in history])
        n = np.array([h["worlds_finite"] for h in history], np.float64)
        snr = np.abs(g) / np.maximum(sd / np.sqrt(np.maximum(n, 1.0)), 1e-30)
        out[k.path] = dict(
            abs_mean_median=float(np.nanmedian(np.abs(g))),
            std_across_worlds_median=float(np.nanmedian(sd)),
            snr_median=float(np.nanmedian(snr)),
        )
    return out


def report_markdown(report: Mapping[str, Any]) -> str:
    """The held-out table (means, paired differences tuned - other with 95% CIs) and the budgets."""
    t, g, h = report["tune"], report["grid"], report["heldout"]
    lines = [
        f"# uavjax tune {report['source']} ({report['objective']} objective)",
        "",
        f"Tuning: {t['steps']} steps of {t['segment_s']:g} s on {t['worlds']} worlds "
        f"({t['budget_world_s']:.0f} simulated world-s forward, plus the backward pass), {t['wall_s']:.0f} s wall "
        f"(first step, compile included: {t['first_step_s']:.0f} s).",
    ]
    if g:
        lines.append(
            f"Grid: {g['points']} points, each over the horizon on the first {g['worlds']} training worlds "
            f"({g['budget_world_s']:.0f} simulated world-s), {g['wall_s']:.0f} s wall; best {g['best']}."
        )
    for path, sp in report.get("gradient_spread", {}).items():
        lines.append(
            f"Gradient of {path} (optimiser coordinates, per step, median over steps): |mean over worlds| "
            f"{sp['abs_mean_median']:.3g}, std across worlds {sp['std_across_worlds_median']:.3g}, "
            f"mean / standard error {sp['snr_median']:.2g}."
        )
    lines += ["", f"Held-out worlds: {h['worlds']} (each value set over the tuning horizon from take-off).", ""]
    table = h["table"]
    parts = [k for k in table[0] if k != "values"]
    lines.append("| values | " + " | ".join(report["values"][table[0]["values"]]) + " | " + " | ".join(parts) + " |")
    lines.append("|---" * (1 + len(report["values"]["tuned"]) + len(parts)) + "|")
    for row in table:
        vals = report["values"][row["values"]]
        cells = [f"{v:.4g}" for v in vals.values()]
        for k in parts:
            c = f"{row[k]:.4g}"
            if f"{k}_diff" in row:
                c += (
                    f" (tuned - this: {row[k + '_diff']:+.3g} [{row[k + '_diff_lo']:+.3g}, {row[k + '_diff_hi']:+.3g}])"
                )
            cells.append(c)
        lines.append(f"| {row['values']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def gradient_check(spec: TuneSpec, seg: Segments, warmup: int = 1, h: float = 1e-3) -> list[dict[str, Any]]:
    """jax.grad of one segment against central differences, per training world and knob.

    The segment starts after ``warmup`` segments from take-off at the file's values; ``h`` is the
    step in the optimiser's coordinates. A world is ``comparable`` when both probes flew to the same
    waypoints at every record tick: elsewhere a waypoint switch moved between them, a jump of the
    piecewise smooth loss that no derivative sees.
    """
    params, scenes, keys = _batch(spec.train)
    worlds, wps, state, params = seg.start(params, scenes, keys)
    n_w, n_k = int(scenes.home_w.shape[0]), len(spec.knobs)
    z = jnp.array([k.to_z(v) for k, v in zip(spec.knobs, initial_values(spec), strict=True)])
    z_w = jnp.broadcast_to(z, (n_w, n_k))
    for _ in range(warmup):
        _, state = seg.loss(z_w, worlds, params, wps, state)
    _, g, _ = seg.loss_and_grad(z_w, worlds, params, wps, state)
    g = np.asarray(g, np.float64)
    rows = []
    for i, knob in enumerate(spec.knobs):
        e = jnp.zeros(n_k).at[i].set(h)
        p_plus, _ = seg.loss(z_w + e, worlds, params, wps, state)
        p_minus, _ = seg.loss(z_w - e, worlds, params, wps, state)
        fd = (np.asarray(p_plus["loss"], np.float64) - np.asarray(p_minus["loss"], np.float64)) / (2 * h)
        same = np.asarray(p_plus["_targets"]) == np.asarray(p_minus["_targets"])
        for w in range(n_w):
            rows.append(
                dict(
                    knob=knob.path,
                    world=w,
                    grad=float(g[w, i]),
                    fd=float(fd[w]),
                    rel_err=float(abs(g[w, i] - fd[w]) / max(abs(fd[w]), 1e-12)),
                    comparable=bool(same[w]),
                )
            )
    return rows
