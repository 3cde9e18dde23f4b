"""Training: the jitted LSR train step, data parallelism and the loop (the optimiser's groups:
:mod:`hpe_jax.training.optim`; the loaders: :mod:`hpe_jax.training.loaders`). One module (~530 lines) on
purpose: the state, the step and the loop that checkpoints and resumes it are one thing.

The train state is a pytree of plain arrays (params and BatchNorm statistics as pure dicts split off the
NNX model, optax state, step, RNG): the step is one ``jax.jit`` with donated buffers, the state is
replicated and batches are sharded over all local devices (``jax.sharding``), and orbax saves it as is.

BatchNorm: ``bn_mode="train"`` (default) normalises with batch statistics and updates the running
statistics, as a PyTorch model in ``train()`` mode; ``bn_mode="frozen"`` uses and keeps the running
statistics (a BN left in eval mode while fine-tuning, the behaviour of code that forgets ``train()``);
``bn_mode="hopenet"`` freezes the residual blocks' BNs only (:func:`hpe_jax.nn.model.bn_use_for`).
Non-finite losses never reach a checkpoint: the step flags them, and the loop checks the flags of every
window before it saves and stops with a clear message at the first one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm.auto import tqdm

from hpe_jax.builds.datasets import show_build_progress
from hpe_jax.core.compile_cache import enable_compilation_cache
from hpe_jax.core.fsutil import check_writable_dir, remove_orphan_temps
from hpe_jax.data import official
from hpe_jax.data.pipeline import Loader, normalize_images
from hpe_jax.evaluation.evaluate import evaluate_batches, format_row
from hpe_jax.evaluation.inference import latents_and_angles
from hpe_jax.evaluation.metrics_log import MetricsLog, read_jsonl
from hpe_jax.nn import checkpoint as ckpt_lib
from hpe_jax.nn.losses import latent_loss, lsr_loss, pose_loss
from hpe_jax.nn.model import DTYPES, HeadPoseResNet, bn_use_for, create_model
from hpe_jax.training.config_args import parse_overrides
from hpe_jax.training.configs import Config, get_config
from hpe_jax.training.keys import result_key
from hpe_jax.training.loaders import (
    make_eval_loaders,
    make_train_loader,
    make_validation_loader,
    open_teacher_store,
    sets_used,
)
from hpe_jax.training.optim import make_optimizer, warmup_cosine_lr, with_fresh_heads


class NonFiniteLossError(RuntimeError):
    """The loss became NaN/Inf; the last good checkpoint is kept."""


class Preempted(RuntimeError):
    """SIGTERM (a scheduler's preemption) or SIGINT during training: the current step finished and was
    checkpointed. The command line exits with 128 + the signal's number (143, 130); rerun it to resume."""

    def __init__(self, signum: int, step: int, directory):
        self.signum, self.step, self.exit_code = signum, step, 128 + signum
        super().__init__(
            f"stopped by {signal.Signals(signum).name} after step {step}; checkpoint saved in "
            f"{directory} (step {step}): rerun the same command to resume from it"
        )


class StopSignals:
    """While active, SIGTERM and SIGINT only set ``received`` (the loop stops after the current step);
    a second SIGINT interrupts at once. Only the main thread can install handlers: elsewhere a no-op."""

    def __init__(self):
        self.received: int | None = None
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.received == signal.SIGINT and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


@struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array


# ---------------------------------------------------------------------------------------------------
# Model <-> state.


def split_model(model: HeadPoseResNet):
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return graphdef, params.to_pure_dict(), batch_stats.to_pure_dict()


def merge_model(graphdef, params, batch_stats) -> HeadPoseResNet:
    return nnx.merge(graphdef, nnx.State(params), nnx.State(batch_stats))


def model_meta(cfg: Config, model: HeadPoseResNet, **extra) -> dict:
    """What an export needs to be used correctly: architecture, input, decoding, provenance."""
    del model  # its latent size follows from the depth (checked against the weights when opened)
    return ckpt_lib.model_record(
        cfg.depth,
        cfg.image_size,
        angle_mode=resolve_angle_mode(cfg).angle_mode,
        eval_k=cfg.eval_k,
        dtype=cfg.dtype,
        config=cfg.to_dict(),
        **extra,
    )


def host_rows(x: jax.Array) -> np.ndarray:
    """This process's rows of a batch-sharded array (the whole array in a single process)."""
    if jax.process_count() == 1:
        return np.asarray(x)
    shards = {s.index[0].start or 0: s.data for s in x.addressable_shards}  # replicas share a start
    return np.concatenate([np.asarray(shards[k]) for k in sorted(shards)])


def resolve_angle_mode(cfg: Config) -> Config:
    """``cfg`` with ``angle_mode`` decided (the one place it is): the config's own when set, else the mode
    recorded by the weights it starts from (``init_checkpoint``, else ``teacher_checkpoint``: a Hopenet
    import records ``"hopenet"``), else ``"centre"``."""
    if cfg.angle_mode is not None:
        return cfg
    source = cfg.init_checkpoint or cfg.teacher_checkpoint
    mode = ckpt_lib.read_model_meta(source).get("angle_mode", "centre") if source else "centre"
    return cfg.replace(angle_mode=mode)


class Trainer:
    """Holds the model definition, optimizer, mesh and jitted functions for one config."""

    def __init__(
        self,
        cfg: Config,
        *,
        init_export: str | None = None,
        teacher_export: str | None = None,
        total_steps: int | None = None,
    ):
        self.cfg = cfg = resolve_angle_mode(cfg.validate())
        self.total_steps = total_steps  # the run's length, for a learning-rate schedule
        init_export = init_export or cfg.init_checkpoint
        build = functools.partial(create_model, cfg.depth, conv_path=cfg.conv_path, dtype=cfg.dtype, seed=cfg.seed)
        # Every weight comes from the export: shapes suffice (the random initialisers are slow on CPU).
        model = nnx.eval_shape(build) if init_export and cfg.init_parts == "all" else build()
        self.latent_dim = model.latent_dim
        self.graphdef, params, batch_stats = split_model(model)
        self.init_meta = None
        if init_export:
            self.init_meta = ckpt_lib.read_model_meta(init_export)
            ckpt_lib.check_weights_agree(init_export, self.init_meta)
            if int(self.init_meta["depth"]) != cfg.depth:
                raise ckpt_lib.CheckpointError(
                    f"{init_export}: a ResNet-{self.init_meta['depth']} export cannot initialise a ResNet-{cfg.depth}"
                )
            loaded, batch_stats = ckpt_lib.load_weights(init_export, params, batch_stats)
            params = with_fresh_heads(loaded, params) if cfg.init_parts == "backbone" else loaded
        self.tx = make_optimizer(cfg, params, total_steps)
        # Kept so init_state() needs no second model construction (slow on CPU for ResNet-50).
        self._init_weights = (params, batch_stats)
        if cfg.batch_size % jax.device_count():
            raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {jax.device_count()} devices")
        self.mesh = jax.make_mesh((jax.device_count(),), ("data",))
        self.replicated = NamedSharding(self.mesh, P())
        self.data_sharding = NamedSharding(self.mesh, P("data"))
        self.teacher = None
        if cfg.latent_loss == "online":
            teacher_export = teacher_export or init_export
            if not teacher_export:
                raise ValueError("teacher_mode='online' needs a teacher export (init_checkpoint)")
            t = ckpt_lib.load_weights(teacher_export, params, batch_stats)
            self.teacher = jax.device_put(t, self.replicated)
        self._train_step = jax.jit(self._step, donate_argnums=(0,))
        self._hyper = jax.device_put({"alpha": np.float32(cfg.alpha), "beta": np.float32(cfg.beta)}, self.replicated)
        self._predict = jax.jit(self._predict_fn)

    # -- state ----------------------------------------------------------------------------------
    def init_state(self, params=None, batch_stats=None) -> TrainState:
        if params is None:
            # Fresh copies: the train step donates (invalidates) the state's buffers.
            params, batch_stats = jax.tree.map(lambda x: jnp.array(x, copy=True), self._init_weights)
        state = TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            batch_stats=batch_stats,
            opt_state=self.tx.init(params),
            rng=jax.random.key_data(jax.random.key(self.cfg.seed)),
        )
        return jax.device_put(state, self.replicated)

    def model(self, state: TrainState) -> HeadPoseResNet:
        return merge_model(self.graphdef, state.params, state.batch_stats)

    def learning_rate(self, step: int) -> float:
        """The residual stages' learning rate at update ``step`` (0-based): ``lr``, or the cosine schedule's
        value there (the stem and the heads train at their multiples of it)."""
        if self.cfg.lr_schedule == "constant" or not self.total_steps:
            return float(self.cfg.lr)
        warmup = int(round(self.cfg.warmup_frac * self.total_steps))
        decay = max(self.total_steps, warmup + 1)
        return float(warmup_cosine_lr(self.cfg.lr, jnp.asarray(step), jnp.asarray(warmup), jnp.asarray(decay)))

    # -- step -----------------------------------------------------------------------------------
    def _step(self, state: TrainState, batch: dict, hyper: dict):
        # alpha and beta are traced, not baked in: cells of a sweep then share one compiled step
        # (and the persistent compilation cache hits across processes).
        cfg = self.cfg
        alpha, beta = hyper["alpha"], hyper["beta"]
        dtype = DTYPES[cfg.dtype]
        x = normalize_images(batch["image"], dtype)
        valid = batch["valid"]
        teacher_latent = None
        if cfg.latent_loss == "online":
            t_params, t_stats = self.teacher
            tmodel = merge_model(self.graphdef, t_params, t_stats)
            teacher_latent = jax.lax.stop_gradient(
                tmodel.embed(normalize_images(batch["clean_image"], dtype), train=False)
            )
        elif cfg.latent_loss == "store":
            teacher_latent = batch["teacher_latent"]

        def loss_fn(params):
            model = merge_model(self.graphdef, params, state.batch_stats)
            latent, logits = model(x, train=True, use_running_average=bn_use_for(cfg.bn_mode))
            pose, terms = pose_loss(logits, batch["angles"], alpha, mode=cfg.angle_mode, valid=valid)
            terms = dict(terms, pose=pose)
            total = pose
            if teacher_latent is not None:
                lat = latent_loss(latent, teacher_latent, valid=valid)
                terms["latent"] = lat
                total = lsr_loss(pose, lat, beta)
            new_stats = nnx.state(model, nnx.BatchStat).to_pure_dict()
            return total, (terms, new_stats)

        (loss, (terms, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = self.tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(step=state.step + 1, params=params, batch_stats=new_stats, opt_state=opt_state)
        # A non-finite loss is flagged, not masked (a select over the whole state cost 5-8% of the step
        # at 32 px): the loop checks every window before it checkpoints and stops at the first one.
        metrics = dict(terms, loss=loss, nonfinite=(~jnp.isfinite(loss)).astype(jnp.int32))
        return new, metrics

    def train_step(self, state: TrainState, batch: dict):
        return self._train_step(state, self.shard_batch(batch), self._hyper)

    def shard_batch(self, batch: dict) -> dict:
        keys = ["image", "angles", "valid"]
        extra = {"none": [], "online": ["clean_image"], "store": ["teacher_latent"]}
        keys += extra[self.cfg.latent_loss]
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing} (beta={self.cfg.beta}, teacher_mode={self.cfg.teacher_mode!r})")
        return {k: self._global(batch[k]) for k in keys}

    def _global(self, rows):
        # Under jax.distributed the Loader gives each host its rows of the global batch.
        if jax.process_count() > 1:
            return jax.make_array_from_process_local_data(self.data_sharding, np.asarray(rows))
        return jax.device_put(rows, self.data_sharding)

    # -- inference ------------------------------------------------------------------------------
    def _predict_fn(self, params, batch_stats, images):
        model = merge_model(self.graphdef, params, batch_stats)
        latent, angles = latents_and_angles(model, images, self.cfg.angle_mode, DTYPES[self.cfg.dtype])
        return angles, latent

    def predict(self, state: TrainState, images):
        """Angles and latents of ``images`` (under jax.distributed: this host's rows, as it passed them)."""
        angles, latent = self._predict(state.params, state.batch_stats, self._global(images))
        return host_rows(angles), host_rows(latent)

    def evaluate(self, state: TrainState, loader: Loader) -> dict:
        # Every host scores the whole set: gather the hosts' rows first.
        gather = (
            None
            if jax.process_count() == 1
            else (lambda a: np.asarray(multihost_utils.process_allgather(a, tiled=True)))
        )
        return evaluate_batches(lambda images: self.predict(state, images)[0], loader.epoch(0), gather=gather)


# ---------------------------------------------------------------------------------------------------
# The loop.


@dataclasses.dataclass
class FitResult:
    state: TrainState
    metrics: dict  # eval set name -> MAE metrics
    export: Path
    steps: int
    wall_s: float
    resumed_from: int | None
    # Passes over the training data run: fewer than ``epochs`` where the stopping rule ended the run.
    epochs: float | None = None
    stopped_by_plateau: bool = False


def resume_key(cfg: Config) -> str:
    """What a checkpoint must have been made with to be resumed by ``cfg``: its result key (so a
    bookkeeping change such as ``num_threads`` resumes) plus the fingerprint of its initial weights."""
    return result_key(cfg, ckpt_lib.fingerprint(cfg.init_checkpoint) if cfg.init_checkpoint else "")


def _checkpoint_key(meta: dict, extra_of: Config) -> str | None:
    if "result_key" in meta:
        return meta["result_key"]
    if "config_json" in meta:  # checkpoints of older versions: the whole config only
        old = Config.from_dict(json.loads(meta["config_json"]))
        return result_key(old, ckpt_lib.fingerprint(extra_of.init_checkpoint) if extra_of.init_checkpoint else "")
    return None


def run_steps(cfg: Config, steps_per_epoch: int) -> int:
    """The number of steps a run of ``cfg`` takes: ``epochs`` passes, capped by ``max_steps``."""
    total = cfg.epochs * steps_per_epoch
    return total if cfg.max_steps is None else min(cfg.max_steps, total)


def plateau_reached(history: Sequence[float], checks: int, tol: float) -> bool:
    """The stopping rule: the latest validation error improved by less than ``tol`` (relative) on the
    one ``checks`` checks before it (a worse error counts as no improvement)."""
    return checks > 0 and len(history) > checks and history[-1] > (1.0 - tol) * history[-1 - checks]


def logged_validation(path: Path) -> list[tuple[int, float]]:
    """``(step, validation error)`` of every check a (resumed) run's ``metrics.jsonl`` holds, in order."""
    return [(int(r["step"]), float(r["val"]["mean"])) for r in read_jsonl(path) if "val" in r] if path.is_file() else []


def is_check_step(cfg: Config, step: int, steps_per_epoch: int) -> bool:
    """Whether the per-epoch evaluation (or the stopping rule's check) comes after ``step``."""
    return (
        step > 0
        and step % steps_per_epoch == 0
        and bool(cfg.eval_every_epochs)
        and (step // steps_per_epoch) % cfg.eval_every_epochs == 0
    )


def fit(
    cfg: Config,
    workdir,
    train_loader: Loader,
    eval_loaders: dict[str, Loader] | None = None,
    *,
    trainer: Trainer | None = None,
    progress: bool = True,
    stop_after_steps: int | None = None,
    val_loader: Loader | None = None,
) -> FitResult:
    """Train (resuming from ``workdir/checkpoints`` if present), evaluate, export ``workdir/model``.

    ``val_loader``: the stopping rule's validation set (``cfg.plateau_checks``), evaluated every
    ``eval_every_epochs`` in place of the eval sets (those once, at the end). ``stop_after_steps`` ends the
    process-local run early without finishing (tests of resume).
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = resolve_angle_mode(cfg)  # as the trainer resolved it
    eval_loaders = eval_loaders or {}
    ckpts = train_checkpoints(cfg, workdir)
    spe = train_loader.steps_per_epoch
    total = run_steps(cfg, spe)
    trainer = trainer or Trainer(cfg, total_steps=total)
    if cfg.lr_schedule != "constant" and trainer.total_steps != total:
        raise ValueError(
            f"the trainer's lr schedule spans {trainer.total_steps} steps, this run has {total}: "
            f"build it with Trainer(cfg, total_steps={total})"
        )
    state = trainer.init_state()
    key = resume_key(cfg)
    restored = ckpts.restore_resumable(state, say=lambda msg: print(msg, file=sys.stderr, flush=True))
    resumed_from = None
    if restored is not None:
        state, meta, resumed_from = restored
        state = jax.device_put(state, trainer.replicated)
        if _checkpoint_key(meta, cfg) != key:
            raise ckpt_lib.CheckpointError(
                f"{workdir}: its checkpoints were made with a different config; use a new workdir or delete it"
            )
    log = MetricsLog(workdir, resume_step=resumed_from or 0, tensorboard=cfg.tensorboard)
    step = int(state.step)
    checks = logged_validation(log.path) if val_loader is not None else []
    if val_loader is not None and is_check_step(cfg, step, spe) and (not checks or checks[-1][0] != step):
        # Killed between its end-of-epoch checkpoint and that epoch's check: the check first.
        val = trainer.evaluate(state, val_loader)
        log.append({"step": step, "val": val})
        checks.append((step, float(val["mean"])))
    val_history = [v for _, v in checks]
    plateau = plateau_reached(val_history, cfg.plateau_checks, cfg.plateau_tol)  # resumed after it stopped
    remove_orphan_temps(workdir / "model")
    (workdir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1, sort_keys=True))

    t0 = time.time()
    bar = tqdm(total=total, initial=step, desc="train", unit="step", disable=not progress, dynamic_ncols=True)
    window: list[dict] = []
    window_t, window_imgs = time.time(), 0
    last_eval: tuple[int, dict] | None = None  # (step, metrics) of the latest per-epoch evaluation

    def check_and_log():
        nonlocal window, window_t, window_imgs
        if not window:
            return
        rows = jax.device_get(window)
        if any(int(r["nonfinite"]) for r in rows):
            bad = next(i for i, r in enumerate(rows) if int(r["nonfinite"]))
            bad_step = step - len(rows) + bad + 1
            raise NonFiniteLossError(
                f"loss became non-finite at step {bad_step} (lr={cfg.lr}, alpha={cfg.alpha}, beta={cfg.beta}); "
                f"training stopped, last good checkpoint kept in {ckpts.directory} (step {ckpts.latest_step()})"
            )
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "nonfinite"}
        dt = max(time.time() - window_t, 1e-9)
        row = {
            "step": step,
            "epoch": (step - 1) // spe,
            "images_per_s": window_imgs / dt,
            "lr": trainer.learning_rate(step - 1),
            **mean,
        }
        log.append(row)
        # The parts, not the total: the pose loss's scale grows with alpha (CE + alpha * MSE in deg^2,
        # summed over the angles) and the total's with beta, so a total alone is not comparable across
        # cells. metrics.jsonl keeps the total and every part.
        parts = {k: f"{mean[k]:.3f}" for k in ("pose", "latent") if k in mean}
        bar.set_postfix(**parts, img_s=f"{row['images_per_s']:.0f}")
        window, window_t, window_imgs = [], time.time(), 0

    def save(at: int):
        ckpts.save(at, state, {"step": at, "epoch": at // spe, "config_json": cfg.to_json(), "result_key": key})

    try:
        with StopSignals() as stop:
            while step < total and not plateau:
                epoch, pos = divmod(step, spe)
                for batch in train_loader.epoch(epoch, pos):
                    state, m = trainer.train_step(state, batch)
                    step += 1
                    window.append(m)
                    window_imgs += int(batch["valid"].sum())
                    bar.update(1)
                    end_of_epoch = step % spe == 0
                    if step % cfg.log_every_steps == 0 or end_of_epoch or step == total:
                        check_and_log()
                    if step % cfg.checkpoint_every_steps == 0 or end_of_epoch or step == total:
                        check_and_log()  # never checkpoint a state whose window had a NaN
                        save(step)
                    if end_of_epoch and is_check_step(cfg, step, spe) and (eval_loaders or val_loader is not None):
                        if val_loader is not None:  # a stopping rule's check: the validation set only
                            first = trainer.evaluate(state, val_loader)
                            log.append({"step": step, "val": first})
                            val_history.append(float(first["mean"]))
                            plateau = plateau_reached(val_history, cfg.plateau_checks, cfg.plateau_tol)
                        else:
                            ev = {name: trainer.evaluate(state, ld) for name, ld in eval_loaders.items()}
                            last_eval = (step, ev)
                            log.append({"step": step, "eval": ev})
                            first = next(iter(ev.values()))
                        if cfg.best_metric:
                            ckpts.save_best(
                                step,
                                state,
                                {"step": step, "config_json": cfg.to_json(), "result_key": key},
                                {cfg.best_metric: first[cfg.best_metric]},
                            )
                    if stop.received:  # preempted: checkpoint this step, so that nothing finished is lost
                        check_and_log()
                        save(step)
                        ckpts.close()
                        raise Preempted(stop.received, step, ckpts.directory)
                    if stop_after_steps is not None and step >= stop_after_steps:
                        bar.close()
                        ckpts.close()
                        return FitResult(state, {}, workdir / "model", step, time.time() - t0, resumed_from)
                    if step >= total or plateau:
                        break
    finally:
        bar.close()
        log.close()

    if last_eval is not None and last_eval[0] == step:  # the last epoch's evaluation is of this very state
        metrics = last_eval[1]
    else:
        metrics = {name: trainer.evaluate(state, ld) for name, ld in eval_loaders.items()}
    for name, m in metrics.items():
        log.append({"step": step, "eval_set": name, **m})
    model = trainer.model(state)
    export = ckpt_lib.export_model(
        workdir / "model",
        state.params,
        state.batch_stats,
        model_meta(cfg, model, steps=step, eval=metrics, init_checkpoint=cfg.init_checkpoint),
    )
    ckpts.close()
    return FitResult(state, metrics, export, step, time.time() - t0, resumed_from, step / spe, plateau)


def train_checkpoints(cfg: Config, workdir: Path) -> ckpt_lib.TrainCheckpoints:
    return ckpt_lib.TrainCheckpoints(workdir / "checkpoints", keep=cfg.keep_checkpoints, best_metric=cfg.best_metric)


def run(cfg: Config, workdir, *, progress: bool = True) -> FitResult:
    """Train ``cfg`` on its datasets and evaluate on its eval sets (with the teacher store if beta > 0)."""
    loader = make_train_loader(cfg)
    trainer = Trainer(cfg, total_steps=run_steps(cfg, loader.steps_per_epoch))
    if cfg.latent_loss == "store":
        loader.teacher = open_teacher_store(cfg, trainer.latent_dim, loader.source)
    return fit(
        cfg,
        workdir,
        loader,
        make_eval_loaders(cfg),
        trainer=trainer,
        progress=progress,
        val_loader=make_validation_loader(cfg),
    )


def run_config_command(args, start, clean=lambda cfg: None):
    """A training command's common part (``hpe_jax.train``, ``hpe_jax.lsr``): the preset with ``--set``,
    its occluders, the official folders it reads (``clean(cfg)``: with the clean twins,
    :func:`~hpe_jax.training.loaders.sets_used`) and the workdir checked, then ``start(cfg)``. Returns
    ``(0, result)``, or ``(exit status, None)`` after one line on stderr."""
    show_build_progress(not args.no_progress)
    try:
        cfg = get_config(args.preset, **parse_overrides(args.set)).check_occluders()
        official.check_present(sets_used(cfg, clean=clean(cfg)))
        check_writable_dir(args.workdir)
        return 0, start(cfg)
    except Preempted as e:
        print(f"preempted: {e}", file=sys.stderr)
        return e.exit_code, None
    except (ValueError, FileNotFoundError, PermissionError, NonFiniteLossError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2, None


def run_cli(args) -> int:
    """The command once its arguments are parsed (:mod:`hpe_jax.cli`)."""

    def start(cfg):
        enable_compilation_cache()
        return run(cfg, args.workdir, progress=not args.no_progress)

    rc, res = run_config_command(args, start)
    if rc:
        return rc
    for name, m in res.metrics.items():
        print(format_row(name, m))
    print(f"model exported to {res.export} after {res.steps} steps in {res.wall_s:.0f} s")
    return 0
