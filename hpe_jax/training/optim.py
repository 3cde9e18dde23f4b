"""The optimiser: Adam with Hopenet's parameter groups (stem, residual stages, heads at their multipliers)
and the run's learning-rate schedule (constant, or warm-up + cosine)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from hpe_jax.training.configs import Config

STEM = ("conv1", "bn1")
HEADS = ("fc_yaw", "fc_pitch", "fc_roll")
LR_SCHEDULES = ("constant", "cosine")


def param_group(path: tuple) -> str:
    """'stem' (conv1, bn1), 'heads' (fc_*), or 'stages' (layer1..4) for a params-tree path."""
    top = str(getattr(path[0], "key", path[0]))
    if top in STEM:
        return "stem"
    if top in HEADS:
        return "heads"
    return "stages"


def with_fresh_heads(loaded, fresh):
    """``loaded`` params with the heads (fc_yaw/fc_pitch/fc_roll) of ``fresh``: ``init_parts="backbone"``."""
    return {k: (fresh[k] if k in HEADS else v) for k, v in loaded.items()}


def param_labels(params):
    return jax.tree_util.tree_map_with_path(lambda p, _: param_group(p), params)


class RunScheduleState(NamedTuple):
    """The step count and the schedule's length, as state: a compile-time length would give every run
    length its own compiled train step (a sweep whose cells train for different epochs compiles once)."""

    count: jax.Array  # updates applied so far
    warmup: jax.Array  # steps of linear warm-up from 0
    decay: jax.Array  # the schedule's length, warm-up included (>= warmup + 1)


def warmup_cosine_lr(peak: float, count, warmup, decay):
    """``optax.warmup_cosine_decay_schedule(0, peak, warmup, decay, end_value=0)(count)``'s formula with
    ``warmup`` and ``decay`` traced (equal to float32 rounding: XLA no longer folds them as constants)."""
    warm = (0.0 - peak) * (1 - jnp.clip(count, 0, warmup) / jnp.maximum(warmup, 1)) + peak
    t = jnp.minimum(count - warmup, (decay - warmup).astype(jnp.float32))
    cosine = peak * (0.5 * (1 + jnp.cos(jnp.pi * t / (decay - warmup).astype(jnp.float32))))
    return jnp.where(count < warmup, warm, cosine)


def scale_by_run_schedule(cfg: Config, base_lr: float, total_steps: int | None) -> optax.GradientTransformation:
    """Updates times ``-lr(step)``: ``base_lr`` constant, or warm-up + cosine decay to 0 over
    ``total_steps`` (``cfg.lr_schedule``), the length held in the optimizer state."""
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {cfg.lr_schedule!r}")
    if cfg.lr_schedule == "constant":
        return optax.scale_by_learning_rate(base_lr)
    if not total_steps or total_steps < 1:
        raise ValueError(f"lr_schedule={cfg.lr_schedule!r} needs the run's total steps, got {total_steps!r}")
    warmup = int(round(cfg.warmup_frac * total_steps))

    def init(params):
        del params
        return RunScheduleState(
            jnp.zeros([], jnp.int32),
            jnp.asarray(warmup, jnp.int32),
            jnp.asarray(max(total_steps, warmup + 1), jnp.int32),
        )

    def update(updates, state, params=None):
        del params
        lr = warmup_cosine_lr(base_lr, state.count, state.warmup, state.decay)
        updates = jax.tree.map(lambda u: jnp.array(-lr, dtype=u.dtype) * u, updates)
        return updates, state._replace(count=optax.safe_int32_increment(state.count))

    return optax.GradientTransformation(init, update)


def make_optimizer(cfg: Config, params, total_steps: int | None = None) -> optax.GradientTransformation:
    """Adam per group at lr x multiplier; a group with multiplier 0 is frozen (no Adam state).

    ``total_steps`` (the run's length) is needed by ``lr_schedule="cosine"`` only.
    """
    mults = {"stem": cfg.lr_mult_stem, "stages": cfg.lr_mult_stages, "heads": cfg.lr_mult_heads}
    transforms = {
        g: optax.set_to_zero()
        if m == 0
        else optax.chain(optax.scale_by_adam(), scale_by_run_schedule(cfg, cfg.lr * m, total_steps))
        for g, m in mults.items()
    }
    return optax.multi_transform(transforms, param_labels(params))
