"""Training the recognizer: `pram train WORK [--preset cpu|paper] [--max-steps N] [--max-minutes M]`.

Everything that shapes the weights is counted in steps, never in seconds, so that the same WORK and
seed give the same recognizer on an idle or a busy machine. The learning rate warms up and follows a
cosine over max_steps, or, without max_steps, over the horizon (horizon_steps, or horizon_epochs passes
over the training samples where that is more); in that default the precision on
the held-out views is checked every eval_every_steps (max_validations times in a longer run), a plateau
after the warmup cuts the rate, and the plateau after
the last cut ends the run. max_minutes is only a cap: a run it stops is not reproducible, and says so.
WORK/recognizer_last.pt holds everything to resume (weights, optimizer, step, elapsed time, history);
WORK/recognizer.pt is the best model by precision on held-out augmented reference views. It is only
replaced by a model that is better on those views than the one already there (or with force), and
the one it replaces is kept as recognizer.pt.prev.

`train_recognizer(work, config, options)` runs the steps in order: the training data (`prepare_data`),
the model (`TrainingRun`: seeded model, optimizer and batch generator), the checkpoint to resume
(`TrainingRun.resume`), the bar a new model must pass (`TrainingRun.set_bar`), the loop
(`TrainingRun.loop`: batches, validations, plateaus, checkpoints) and the summary (`TrainingRun.finish`).
The schedule, the augmentation and the seed are the TrainConfig (saved with the checkpoint, and
compared when resuming); the model preset and how the run runs (force, resume, device, data given
directly, the engine) are its TrainOptions.

In a torch.distributed process group of N processes (`pram train --engine ray --workers N`:
pram.recognition.distributed) every process runs the same TrainingRun: the same seeded batches, each
process the forward and backward pass of its share of every batch (samples rank, rank + N, ...), the
model wrapped in DistributedDataParallel, and the loss normalised by the whole batch's label counts, so
that the averaged gradient is the whole batch's; validations are shared out and summed, and the time
that stops a capped run is the processes' mean, so that every process takes the same decisions.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .. import PramError
from ..config import TrainConfig
from ..engine.base import Engine
from ..io_utils import atomic_path, write_json
from ..work import WorkDir
from .distributed import all_sum, process_group, train_on_engine
from .model import Recognizer, count_parameters, predicted_labels, recognizer_config, save_recognizer
from .samples import IGNORE, BatchSampler, Sample, TrainingData, training_data

logger = logging.getLogger("pram")


def loss_weights(labels: torch.Tensor, counts: tuple[float, float] | None = None) -> torch.Tensor:
    """Paper weights for labels (M,) without ignored entries: m0/m for labelled keypoints,
    1 - m0/m for label 0 (m0 = number of label-0 keypoints, m = all; `counts` (m, m0) of the whole
    batch when these labels are a share of it)."""
    if counts is None:
        r = (labels == 0).sum().float() / max(labels.numel(), 1)
    else:
        r = torch.tensor(counts[1] / max(counts[0], 1), dtype=torch.float32, device=labels.device)
    return torch.where(labels > 0, r, 1 - r)


def label_counts(labels: torch.Tensor) -> tuple[float, float]:
    """(m, m0): the known labels and the label-0 ones."""
    return float((labels != IGNORE).sum()), float((labels == 0).sum())


def weighted_cross_entropy(logits: torch.Tensor, labels: torch.Tensor, label_smoothing: float = 0.0,
                           counts: tuple[float, float] | None = None) -> torch.Tensor:
    """logits (..., C), labels (...) with IGNORE entries left out: -1/m sum_i w_i log S_i,gt (counts: (m,
    m0) of the whole batch these labels are a share of)."""
    logits, labels = logits.reshape(-1, logits.shape[-1]), labels.reshape(-1)
    keep = labels != IGNORE
    logits, labels = logits[keep], labels[keep]
    if labels.numel() == 0:
        return logits.sum() * 0.0
    ce = F.cross_entropy(logits, labels, reduction="none", label_smoothing=label_smoothing)
    m = counts[0] if counts is not None else labels.numel()
    return (loss_weights(labels, counts) * ce).sum() / max(m, 1)


def label0_share(samples: list[Sample]) -> float:
    """Share of label 0 among the known labels of the training samples (the r of the loss weights)."""
    zero = sum(int((s.labels == 0).sum()) for s in samples)
    known = sum(int((s.labels != IGNORE).sum()) for s in samples)
    return round(zero / known, 6) if known else 0.0


def lr_factor(progress: float, warmup: float, final: float) -> float:
    if progress < warmup:
        return max(progress / warmup, 0.01)
    p = min((progress - warmup) / max(1 - warmup, 1e-9), 1.0)
    return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * p))


@torch.inference_mode()
def precision_counts(model: Recognizer, samples: list[Sample]) -> np.ndarray:
    """(correct, known, correct labelled, labelled) keypoints of samples."""
    out = np.zeros(4, np.int64)
    for s in samples:
        pred = model.predict_labels(s.keypoints, s.descriptors, s.image_size)
        known = s.labels != IGNORE
        ok = (pred == s.labels) & known
        lab = s.labels > 0
        out += [int(ok.sum()), int(known.sum()), int((ok & lab).sum()), int(lab.sum())]
    return out


def precision_of(counts: np.ndarray) -> dict[str, float]:
    correct, total, correct_l, total_l = (int(v) for v in counts)
    return {"precision": correct / max(total, 1), "precision_labelled": correct_l / max(total_l, 1)}


def evaluate_samples(model: Recognizer, samples: list[Sample]) -> dict[str, float]:
    """Precision@1 over the known-label keypoints of samples (all of them, and labelled ones only)."""
    return precision_of(precision_counts(model, samples))





@dataclass
class TrainOptions:
    """The model preset and how one training run runs, besides its TrainConfig."""
    preset: str = "cpu"  # the model size (recognition.model presets: cpu, paper)
    # start afresh even from a checkpoint of another model or training configuration, and replace
    # recognizer.pt by this run's best even if it is worse
    force: bool = False
    resume: bool = True  # from WORK/recognizer_last.pt when it was made for the same map and configuration
    # `pram train --resume`: a checkpoint of this map, model and training configuration must be there
    # to go on from (else a PramError); without it a missing or other checkpoint starts afresh
    require_resume: bool = False
    # after `pram update`: train a new model rather than fine-tune the updated map's recognizer.pt
    from_scratch: bool = False
    model_overrides: dict[str, Any] | None = None  # RecognizerConfig fields over the preset's (tests, experiments)
    data: TrainingData | None = None  # the training data, instead of making it from WORK (tests)
    landmark_map: Any = None  # the map (or a stand-in with map_id, num_landmarks) instead of WORK/map.h5
    num_threads: int | None = None  # torch threads
    device: str | torch.device | None = None  # None: cuda when available, else cpu
    progress: bool = True  # the tqdm bar
    # run after each validation with the model and the validation record (experiments); its time is not
    # counted in the training time
    on_eval: Callable[[Recognizer, dict[str, Any]], Any] | None = None
    # where training runs: None or the local engine, this process; another (--engine ray), on its
    # workers (its --workers of them, 1 by default) through pram.recognition.distributed
    engine: Engine | None = None


def train_config(config: TrainConfig | None = None, max_minutes: float | None = None,
                 max_steps: int | None = None) -> TrainConfig:
    """A copy of `config` (default TrainConfig()) with the command line's caps over it, checked
    (`pram train --max-minutes / --max-steps`, `pram run`)."""
    from ..validation import check_minutes
    cfg = dataclasses.replace(config or TrainConfig())
    if max_minutes is not None:
        cfg.max_minutes = check_minutes(max_minutes)
    if max_steps is not None:
        cfg.max_steps = int(max_steps)
    return cfg


def horizon_steps(cfg: TrainConfig, num_samples: int) -> int:
    """A default run's step budget for this many training samples: horizon_steps, or horizon_epochs
    passes over them where that is more."""
    return max(int(cfg.horizon_steps), math.ceil(cfg.horizon_epochs * num_samples / max(cfg.batch_size, 1)))


def cap_minutes(cfg: TrainConfig, total_steps: int) -> float:
    """The time cap of a run of total_steps: max_minutes, or cap_minutes_per_1000_steps per 1,000
    steps, at least 30 minutes."""
    if cfg.max_minutes is not None:
        return float(cfg.max_minutes)
    return max(30.0, cfg.cap_minutes_per_1000_steps * total_steps / 1000)


def train_recognizer(work: Path | str | WorkDir, config: TrainConfig | None = None,
                     options: TrainOptions | None = None) -> dict[str, Any]:
    """Train (or resume training) the recognizer of the map in WORK. Returns a summary dict that is also
    written to WORK/training_summary.json."""
    work = WorkDir.of(work)
    cfg = train_config(config)
    if cfg.max_steps is not None and cfg.max_steps < 0:
        raise PramError(f"--max-steps must be >= 0, got {cfg.max_steps}")
    opts = options or TrainOptions()
    if opts.num_threads:
        torch.set_num_threads(opts.num_threads)
    if opts.engine is not None and not opts.engine.is_local:
        return train_on_engine(work, cfg, opts, prepare_data(work, cfg, opts), run_training)
    device = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    return run_training(work, cfg, opts, prepare_data(work, cfg, opts), device)


def run_training(work: WorkDir, cfg: TrainConfig, opts: TrainOptions, prepared: "PreparedData",
                 device: torch.device) -> dict[str, Any]:
    """The steps of one run (in this process, or in each process of a torch.distributed group): the
    model, the checkpoint to resume, the bar, the loop, the summary."""
    run = TrainingRun(work, cfg, opts, prepared, device)
    if opts.resume:
        run.resume()
    if not opts.from_scratch and run.state["step"] == 0:
        run.start_fine_tune()
    run.set_bar()
    return run.finish(run.loop())


@dataclass
class PreparedData:
    map_id: str  # the recognizer key of the map the recognizer is trained for
    data: TrainingData
    seconds: float  # to make it


def prepare_data(work: WorkDir, cfg: TrainConfig, opts: TrainOptions) -> PreparedData:
    """The map's key and landmark count, and the training data (made from WORK unless given)."""
    map_id, num_landmarks = _load_map_meta(work, opts.landmark_map)
    t0 = time.perf_counter()
    data = opts.data
    if data is None:
        data = training_data(work, num_landmarks + 1, cfg.num_augmented, cfg.num_validation_views,
                             seed=cfg.seed, densify_px=cfg.densify_labels_px)
    seconds = time.perf_counter() - t0
    if data.num_classes != num_landmarks + 1:
        raise PramError(f"training data has {data.num_classes} classes, the map {num_landmarks + 1}")
    return PreparedData(map_id, data, seconds)


def _load_map_meta(work: WorkDir, landmark_map: Any) -> tuple[str, int]:
    if landmark_map is None:
        path = work.map
        if not path.is_file():
            raise PramError(f"missing {path}; run `pram map` first")
        from ..mapfile import load_map
        landmark_map = load_map(path)
    key = getattr(landmark_map, "recognizer_key", landmark_map.map_id)  # a LandmarkMap or a stand-in
    return str(key), int(landmark_map.num_landmarks)


def _existing_precision(best_path: Path, map_id: str, data: TrainingData,
                        evaluate: Callable[[Recognizer, list[Sample]], dict[str, float]] = evaluate_samples
                        ) -> float | None:
    """Validation precision of the recognizer already in WORK, None if there is none for this map."""
    from .model import load_recognizer
    if not best_path.is_file():
        return None
    try:
        model = load_recognizer(best_path, map_id, device="cpu")
    except PramError as e:
        logger.info("recognizer: %s is not comparable (%s)", best_path, e)
        return None
    return evaluate(model, data.validation)["precision"]


# TrainConfig fields a run may change when it resumes a checkpoint: caps and bookkeeping, not what
# shapes the weights
RESUMABLE_CHANGES = ("max_minutes", "cap_minutes_per_1000_steps", "max_steps", "checkpoint_every_s")


def _changed_training_fields(saved: dict[str, Any] | None, cfg: TrainConfig) -> list[str]:
    """Fields of cfg that differ from a checkpoint's training configuration (fields the checkpoint
    does not record, from an older version, are not compared)."""
    if not isinstance(saved, dict):
        return []
    now = dataclasses.asdict(cfg)
    return [k for k in now if k in saved and k not in RESUMABLE_CHANGES and saved[k] != now[k]]


def fresh_state() -> dict[str, Any]:
    """The training state recognizer_last.pt saves: step, time, validations, plateau bookkeeping."""
    return {"step": 0, "elapsed_s": 0.0, "best_precision": -1.0, "history": [], "evals": [],
            "lr_scale": 1.0, "lr_cuts": 0, "since_best": 0, "plateau_best": -1.0}


class TrainingRun:
    """One run of training: the seeded model, optimizer and batch generator, its state, and the steps
    train_recognizer calls in turn (resume, set_bar, loop, finish)."""

    def __init__(self, work: WorkDir, cfg: TrainConfig, opts: TrainOptions, prepared: PreparedData,
                 device: torch.device):
        self.work, self.cfg, self.opts, self.device = work, cfg, opts, device
        self.map_id, self.data, self.data_seconds = prepared.map_id, prepared.data, prepared.seconds
        self.last_path, self.best_path = work.recognizer_last, work.recognizer
        self.build_model()
        self.state = fresh_state()
        self.existing: float | None = None  # validation precision of the recognizer already in WORK
        self.bar_precision = -1.0  # what a new best must pass to replace it
        self.replaced = False  # recognizer.pt was replaced by this run (the old one kept as .prev)
        self.ema_loss: float | None = None
        self.ema_prec: float | None = None
        self.rank, self.world = process_group()
        self.forward: torch.nn.Module = self.model  # what the training step runs: DDP in a process group
        self.sampler: BatchSampler | None = None  # made by the loop; it takes the training descriptors over

    @property
    def fine_tune(self) -> dict[str, Any] | None:
        """What a fine-tune after `pram update` trains for (added images, new classes); None otherwise."""
        return self.state.get("fine_tune")

    @property
    def total_steps(self) -> int:
        """The step budget: max_steps, else the horizon (finetune_steps for a fine-tune)."""
        cfg = self.cfg
        if cfg.max_steps is not None:
            return cfg.max_steps
        if self.fine_tune:
            return cfg.finetune_steps
        return horizon_steps(cfg, len(self.data.train))

    @property
    def warmup_steps(self) -> float:
        return self.cfg.warmup_fraction * self.total_steps

    @property
    def eval_every(self) -> int:
        """Steps between validations: eval_every_steps, or fewer validations in a long run."""
        cfg = self.cfg
        return max(int(cfg.eval_every_steps), math.ceil(self.total_steps / max(cfg.max_validations, 1)))

    @property
    def cap_minutes(self) -> float:
        """max_minutes, or without it the cap that grows with the step budget."""
        return cap_minutes(self.cfg, self.total_steps)

    def build_model(self) -> None:
        """The model from the preset (seeded), its AdamW optimizer and the seeded batch generator."""
        cfg, data = self.cfg, self.data
        torch.manual_seed(cfg.seed)
        self.mcfg = recognizer_config(self.opts.preset, data.descriptor_dim, data.num_classes,
                                      **{"train_label0_share": label0_share(data.train),
                                         **(self.opts.model_overrides or {})})
        self.model = Recognizer(self.mcfg).to(self.device)
        self.num_parameters = count_parameters(self.model)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.gen = torch.Generator().manual_seed(cfg.seed)

    def start_fine_tune(self) -> bool:
        """After `pram update` (recognizer.pt stamped for this map, with the update's record): start from
        its weights (its head grown by the new landmarks' classes) instead of a fresh model. False when
        there is nothing to fine-tune."""
        from .model import read_checkpoint
        from .update import pending_update
        if not self.best_path.is_file():
            return False
        try:
            ck = read_checkpoint(self.best_path)
        except PramError:
            return False
        record = pending_update(ck)
        if record is None or ck.get("map_id") != self.map_id:
            return False
        now = dataclasses.asdict(self.mcfg)
        filled = ("num_classes", "train_label0_share", "descriptor_dim")
        differ = [k for k in now if k not in filled and k in ck["config"]
                  and _as_list(ck["config"][k]) != _as_list(now[k])]
        if differ:
            raise PramError(f"{self.best_path} is a {ck['config'].get('preset')} recognizer ({', '.join(differ)} "
                            f"differ from the {self.opts.preset} preset's): give --preset "
                            f"{ck['config'].get('preset')} to fine-tune it, or --from-scratch")
        self.model.load_state_dict(ck["state_dict"])
        self.state["fine_tune"] = {k: record[k] for k in ("added_images", "new_classes", "trained_classes")}
        logger.info("recognizer: fine-tuning %s for the updated map (%d new classes, %d images added)",
                    self.best_path.name, len(record["new_classes"]), len(record["added_images"]))
        return True

    def sample_weights(self) -> np.ndarray | None:
        """A fine-tune's batches: finetune_new_share of the images drawn from those the updates added
        (and their views), the rest from the old ones; None (uniform) otherwise."""
        ft = self.fine_tune
        if not ft:
            return None
        added = set(ft["added_images"])
        new = np.asarray([s.name in added or s.name.split("/", 2)[-1] in added for s in self.data.train], bool)
        if new.all() or not new.any():
            return None
        share = float(np.clip(self.cfg.finetune_new_share, 0.0, 1.0))
        return np.where(new, share / new.sum(), (1 - share) / (~new).sum())

    # resume / checkpoint ------------------------------------------------------------------------
    def resume(self) -> None:
        """Go on from WORK/recognizer_last.pt when it was made for this map, model and training
        configuration (caps aside). Another configuration of the same map is refused without force;
        a checkpoint of another map (or with force) is kept as *.prev and the run starts afresh."""
        from ..validation import keep_previous
        last_path = self.last_path
        if not last_path.is_file():
            if self.opts.require_resume:
                raise PramError(f"--resume: no training to resume in {self.work.root} (no {last_path.name}); "
                                "run `pram train` without --resume to start one")
            return
        try:  # our own file (optimizer and generator state): a full unpickle
            ck = torch.load(last_path, map_location="cpu", weights_only=False)
        except Exception as e:
            raise PramError(f"cannot resume from {last_path} ({type(e).__name__}); delete it to start afresh") from None
        same_map = isinstance(ck, dict) and ck.get("map_id") == self.map_id
        if same_map and self.opts.from_scratch and (ck.get("state") or {}).get("fine_tune"):
            logger.info("recognizer: --from-scratch: not resuming the fine-tune in %s (kept as %s.prev)",
                        last_path, last_path.name)
            keep_previous(last_path)
            return
        same_model = same_map and ck.get("config") == dataclasses.asdict(self.mcfg)
        changed = _changed_training_fields(ck.get("train_config"), self.cfg) if same_map else []
        if self.opts.require_resume and not (same_model and not changed):
            what = ("another map" if not same_map else "another model configuration" if not same_model else
                    f"another training configuration ({', '.join(changed)})")
            raise PramError(f"--resume: {last_path} belongs to {what}; run `pram train` without --resume "
                            "(with --force to start afresh)")
        if same_model and not changed:
            self.model.load_state_dict(ck["state_dict"])
            self.opt.load_state_dict(ck["optimizer"])
            self.gen.set_state(ck["generator"])
            if "torch_rng" in ck:
                torch.set_rng_state(ck["torch_rng"])
            self.state = {**self.state, **ck["state"]}
            logger.info("recognizer: resuming at step %d (%.1f min)", self.state["step"], self.state["elapsed_s"] / 60)
        elif same_map and not self.opts.force:
            what = (f"another training configuration ({', '.join(changed)})" if same_model else
                    f"another model configuration (preset {ck.get('preset', 'unknown')})")
            raise PramError(f"{last_path} was trained with {what}; give --force to start afresh (the old "
                            f"checkpoints are kept as *.prev)")
        else:
            logger.warning("recognizer: %s belongs to another map, model or training config; starting afresh "
                           "(kept as %s.prev)", last_path, last_path.name)
            keep_previous(last_path)

    def set_bar(self) -> None:
        """The recognizer already in WORK sets the bar a new one must pass to replace it (none with force)."""
        self.existing = None if self.opts.force else _existing_precision(self.best_path, self.map_id, self.data,
                                                                          self.evaluate)
        self.bar_precision = -1.0 if self.existing is None else self.existing

    def save_checkpoint(self) -> None:
        """WORK/recognizer_last.pt: everything to resume (saving does not change the weights)."""
        ck = {"map_id": self.map_id, "preset": self.opts.preset, "config": dataclasses.asdict(self.mcfg),
              "train_config": dataclasses.asdict(self.cfg), "state_dict": self.model.state_dict(),
              "optimizer": self.opt.state_dict(), "generator": self.gen.get_state(),
              "torch_rng": torch.get_rng_state(), "state": self.state}
        with atomic_path(self.last_path) as tmp:
            torch.save(ck, tmp)

    # the loop -------------------------------------------------------------------------------------
    def lr_now(self, step: int) -> float:
        """Warmup + cosine over the step budget (times the plateau cuts of a default run)."""
        cfg = self.cfg
        f = lr_factor(step / max(self.total_steps, 1), cfg.warmup_fraction, cfg.final_lr_fraction)
        return cfg.lr * f * self.state["lr_scale"] * (cfg.finetune_lr_factor if self.fine_tune else 1.0)

    def loop(self) -> str:
        """Train until a stop: max_steps, the horizon, a plateau or the max_minutes cap. Returns which."""
        cfg, state = self.cfg, self.state
        if self.sampler is None:  # the training samples' descriptors move into it, once
            self.sampler = BatchSampler(self.data.train, self.device, self.sample_weights(), release=True,
                                        keep=self.data.validation)
        if state["step"] == 0:  # start the head at the class priors: no steps spent learning them
            labels = self.sampler.labels
            counts = torch.bincount(labels[labels != IGNORE], minlength=self.data.num_classes).float()
            prior = torch.log((counts + 1) / (counts.sum() + self.data.num_classes))
            with torch.no_grad():
                if self.fine_tune:  # the trained classes keep theirs; the new ones start at their priors
                    new = torch.as_tensor(self.fine_tune["new_classes"], dtype=torch.long)
                    self.model.head.bias[new] = prior[new].to(self.model.head.bias)
                else:
                    self.model.head.bias.copy_(prior)
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel
            ids = [self.device.index] if self.device.type == "cuda" and self.device.index is not None else None
            self.forward = DistributedDataParallel(self.model, device_ids=ids)
        budget_s = self.cap_minutes * 60
        logger.info("recognizer: %s preset, %d parameters, %d training / %d validation samples",
                    self.opts.preset, self.num_parameters, len(self.data.train), len(self.data.validation))
        self.model.train()
        self.t_start = time.perf_counter() - state["elapsed_s"]
        last_ckpt = state["elapsed_s"]
        stopped_by = None
        bar = tqdm(total=self.total_steps, initial=min(state["step"], self.total_steps), desc="train recognizer",
                   unit="step", disable=not self.opts.progress)
        while True:
            if state["step"] >= self.total_steps:
                stopped_by = "max_steps" if cfg.max_steps is not None else "horizon"
                break
            if state.get("stopped_by") == "plateau" and cfg.max_steps is None:
                stopped_by = "plateau"  # a finished plateau run resumed: nothing more to do
                break
            if self.agreed_elapsed() >= budget_s:
                stopped_by = "max_minutes"
                break
            lr = self.train_step()
            bar.update(1)
            if state["step"] % 20 == 0:
                bar.set_postfix(loss=f"{self.ema_loss:.3f}", prec=f"{self.ema_prec:.3f}", lr=f"{lr:.1e}")
            if state["step"] % self.eval_every == 0:
                self.t_start += self.validate()
                state["elapsed_s"] = time.perf_counter() - self.t_start
                if self.plateau_stop():
                    stopped_by = "plateau"
                    break
            if state["elapsed_s"] - last_ckpt >= cfg.checkpoint_every_s:  # saving does not change the weights
                self.save_checkpoint()
                last_ckpt = state["elapsed_s"]
        bar.close()
        return stopped_by

    def train_step(self) -> float:
        """One batch: forward, weighted loss, backward, clipped AdamW step; the history row. Returns the
        learning rate it used."""
        cfg, state, model = self.cfg, self.state, self.model
        lr = self.lr_now(state["step"])
        for g in self.opt.param_groups:
            g["lr"] = lr
        b = self.sampler.batch(self.gen, cfg.batch_size, cfg.min_keypoints, cfg.max_keypoints, cfg.jitter_px,
                               cfg.scale_range, cfg.shift_range, cfg.rotation_deg, cfg.track_swap)
        counts = None
        if self.world > 1:  # this process's share of the batch, the loss normalised by the whole batch's counts
            b = {k: None if v is None else v[self.rank::self.world] for k, v in b.items()}
            counts = tuple(all_sum(list(label_counts(b["labels"])), self.device))
        logits = self.forward(b["keypoints"], b["descriptors"], b["image_size"], b["mask"])
        # DDP averages the processes' gradients: world x the share's part of the whole-batch loss
        loss = weighted_cross_entropy(logits, b["labels"], cfg.label_smoothing, counts) * self.world
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        self.opt.step()
        with torch.no_grad():
            known = b["labels"] != IGNORE
            pred = predicted_labels(logits.softmax(-1), self.mcfg.train_label0_share)
            prec = float(((pred == b["labels"]) & known).sum() / known.sum().clamp(min=1))
        loss_v = loss.item()
        if self.world > 1:  # the whole batch's
            hits, seen, loss_v = all_sum([float(((pred == b["labels"]) & known).sum()), float(known.sum()),
                                          loss_v / self.world], self.device)
            prec = hits / max(seen, 1.0)
        self.ema_loss = loss_v if self.ema_loss is None else 0.9 * self.ema_loss + 0.1 * loss_v
        self.ema_prec = prec if self.ema_prec is None else 0.9 * self.ema_prec + 0.1 * prec
        state["step"] += 1
        state["elapsed_s"] = time.perf_counter() - self.t_start
        state["history"].append((state["step"], state["elapsed_s"] / 60, loss_v, prec, lr))
        return lr

    def agreed_elapsed(self) -> float:
        """The training time so far; in a process group the processes' mean (the same on every one)."""
        if self.world == 1:
            return self.state["elapsed_s"]
        return all_sum([self.state["elapsed_s"]], self.device)[0] / self.world

    # validation -----------------------------------------------------------------------------------
    def evaluate(self, model: Recognizer, samples: list[Sample]) -> dict[str, float]:
        """evaluate_samples; in a process group each process takes its share of the samples."""
        if self.world == 1:
            return evaluate_samples(model, samples)
        counts = precision_counts(model, samples[self.rank::self.world])
        return precision_of(np.asarray(all_sum([float(c) for c in counts], self.device)))

    def validate(self) -> float:
        """Precision on the held-out views; a new best of this run that passes the bar replaces
        recognizer.pt (the old one kept as .prev once); the plateau count. Returns the seconds the
        on_eval hook took (not training time)."""
        from ..validation import keep_previous
        cfg, state, model = self.cfg, self.state, self.model
        model.eval()
        r = self.evaluate(model, self.data.validation)
        model.train()
        state["evals"].append({"step": state["step"], "minutes": state["elapsed_s"] / 60, **r})
        run_best = r["precision"] > state["best_precision"]
        if run_best:
            state["best_precision"] = r["precision"]
        if run_best and r["precision"] > self.bar_precision:
            if not self.replaced:
                keep_previous(self.best_path)
                self.replaced = True
            save_recognizer(self.best_path, model, self.map_id, step=state["step"], validation=r,
                            minutes=state["elapsed_s"] / 60, train_config=dataclasses.asdict(cfg))
        if r["precision"] > state["plateau_best"] + cfg.plateau_min_delta:
            state["plateau_best"], state["since_best"] = r["precision"], 0
        elif state["step"] > self.warmup_steps:
            state["since_best"] += 1
        if self.opts.on_eval is None:
            return 0.0
        t0 = time.perf_counter()
        model.eval()
        self.opts.on_eval(model, state["evals"][-1])
        model.train()
        return time.perf_counter() - t0

    def plateau_stop(self) -> bool:
        """Without a step budget: cut the learning rate at a plateau; stop at the one after the last cut."""
        cfg, state = self.cfg, self.state
        if cfg.max_steps is not None or state["since_best"] < cfg.plateau_patience:
            return False
        if state["lr_cuts"] >= cfg.plateau_max_cuts:
            return True
        state["lr_cuts"] += 1
        state["lr_scale"] *= cfg.plateau_lr_factor
        state["since_best"] = 0
        logger.info("recognizer: validation plateau at step %d; learning rate x%.2g", state["step"],
                    state["lr_scale"])
        return False

    # save -----------------------------------------------------------------------------------------
    def finish(self, stopped_by: str) -> dict[str, Any]:
        """The last validation (unless the last step had one), the checkpoint, the curves and
        training_summary.json. Returns the summary."""
        cfg, state, work = self.cfg, self.state, self.work
        state["stopped_by"] = stopped_by
        if stopped_by == "max_minutes":
            logger.warning("recognizer: stopped by the %.3g-minute cap at step %d; the same seed on another machine "
                           "gives another model (give --max-steps for a reproducible run)", self.cap_minutes,
                           state["step"])
        if not state["evals"] or state["evals"][-1]["step"] != state["step"]:
            self.t_start += self.validate()
        state["elapsed_s"] = time.perf_counter() - self.t_start
        self.save_checkpoint()
        write_training_curves(work.training_curves, state)
        best = max(state["evals"], key=lambda e: e["precision"])
        kept = self.existing is not None and not self.replaced
        if kept:
            logger.warning("recognizer: this run's best (%.3f) is no better than the recognizer already in %s "
                           "(%.3f); kept it", best["precision"], work.root, self.existing)
        best_path = self.best_path
        summary = {"preset": self.opts.preset, "map_id": self.map_id, "steps": state["step"],
                   "train_minutes": state["elapsed_s"] / 60, "data_seconds": self.data_seconds,
                   "stopped_by": stopped_by, "reproducible": stopped_by != "max_minutes",
                   "step_budget": self.total_steps, "cap_minutes": self.cap_minutes,
                   "parameters": self.num_parameters,
                   "recognizer_bytes": best_path.stat().st_size if best_path.exists() else 0,
                   "train_samples": len(self.data.train), "validation_samples": len(self.data.validation),
                   "best_step": best["step"], "validation_precision": self.existing if kept else best["precision"],
                   "run_validation_precision": best["precision"],
                   "validation_precision_labelled": best["precision_labelled"],
                   "kept_existing_recognizer": kept,
                   "fine_tuned": bool(self.fine_tune),
                   "new_classes": len(self.fine_tune["new_classes"]) if self.fine_tune else 0,
                   "final_train_loss": self.ema_loss, "final_train_precision": self.ema_prec,
                   "recognizer": str(best_path), "curves": str(work.training_curves),
                   "engine": self.opts.engine.name if self.opts.engine is not None else "local",
                   "workers": self.world}
        write_json(work.training_summary, summary)
        logger.info("recognizer: %d steps in %.1f min (stopped by %s), validation precision %.3f", state["step"],
                    summary["train_minutes"], stopped_by, summary["validation_precision"])
        return summary


def _as_list(v: Any) -> Any:
    return list(v) if isinstance(v, (list, tuple)) else v


def write_training_curves(path: Path, state: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    hist = np.asarray(state["history"], dtype=np.float64).reshape(-1, 5)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    if len(hist):
        k = max(1, len(hist) // 50)
        smooth = lambda x: np.convolve(x, np.ones(k) / k, mode="valid")  # noqa: E731
        t = hist[k - 1:, 1]
        axes[0].plot(t, smooth(hist[:, 2]))
        axes[1].plot(t, smooth(hist[:, 3]), label="train batches")
        axes[2].plot(hist[:, 1], hist[:, 4])
    ev = state["evals"]
    if ev:
        axes[1].plot([e["minutes"] for e in ev], [e["precision"] for e in ev], "o-", label="validation views")
        axes[1].plot([e["minutes"] for e in ev], [e["precision_labelled"] for e in ev], "s--",
                     label="validation, labelled only")
    for ax, title in zip(axes, ("weighted loss", "precision@1", "learning rate")):
        ax.set_title(title)
        ax.set_xlabel("minutes")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
