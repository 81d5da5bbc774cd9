"""Training both models on the augmented input space.

Two modes optimise the same objective (the mean per-window loss) with different
batch composition:

- ``"windows"``: batches of windows ``(batch, n_grids, window_samples, p, q)``
  through ``model.forward``; the paper's formulation.
- ``"sequence"``: batches of whole segments ``(batch, n_grids, n_samples, p, q)``
  through ``model.forward_windows``: every window of a segment is scored from one
  pass of the convolutional trunk, so the 95% overlap between windows is computed
  once. Each batch holds all windows of ``batch`` segments.
- ``"span"``: batches of ``batch`` spans of ``span_windows`` consecutive windows,
  each of one (segment, patch, mask) item, through ``forward_windows``: the trunk
  is shared within a span, and a batch holds ``batch`` distinct items. One window
  per span is windows mode, every window of a segment sequence mode.

Determinism: the batch order and online masks are functions of ``(seed, epoch)``
(see :class:`robustemg.training.datasets.BatchLoader`), and the torch generator that
drives dropout layers is reseeded from ``(seed, epoch)`` at the start of every
epoch inside :func:`torch.random.fork_rng`, so a run resumed from a checkpoint
takes exactly the steps an uninterrupted run takes, and the caller's global RNG
state is left untouched.
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import torch

if TYPE_CHECKING:
    from ..models.decoder import Decoder

__all__ = ["TrainConfig", "Trainer", "resolve_device", "EpochMetrics"]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` picks CUDA when present, else the CPU."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} requested but CUDA is not available on this machine")
    return dev


@dataclass
class TrainConfig:
    """Optimisation settings (the ``train`` section of a parameter file).

    Parameters
    ----------
    mode : {"sequence", "windows", "span"}
        Batch composition, see the module docstring.
    epochs : int
        Maximum number of epochs.
    batch_size : int
        Segments (sequence mode), windows (windows mode) or spans (span mode) per batch.
    max_batches_per_epoch : int or None
        Cap on batches per epoch: an epoch then sees a random subset (without
        replacement) of the augmented space, so augmentations of different
        size get the same number of gradient steps.
    lr, lr_decay, weight_decay : float
        Adam learning rate, multiplicative decay per epoch (None: constant) and
        weight decay.
    patience : int or None
        Early stopping: stop after this many epochs without a better validation
        accuracy, and restore the best weights. Needs a validation loader.
    seed : int
        Seeds the per-epoch torch generator (dropout layers).
    device : str
        ``"auto"``, ``"cpu"``, ``"cuda"``...
    amp : bool or None
        Mixed precision (bfloat16 autocast); None = on for CUDA only.
    span_windows : int or None
        Windows per span in span mode (required there, ignored otherwise); the
        loader's :class:`robustemg.training.datasets.SpanDataset` must have the same.
    """

    mode: str = "sequence"
    epochs: int = 30
    batch_size: int = 32
    max_batches_per_epoch: int | None = None
    lr: float = 1e-3
    lr_decay: float | None = None
    weight_decay: float = 0.0
    patience: int | None = None
    seed: int = 0
    device: str = "auto"
    amp: bool | None = None
    span_windows: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("sequence", "windows", "span"):
            raise ValueError(
                f"TrainConfig.mode={self.mode!r}: expected 'sequence', 'windows' or 'span'"
            )
        if self.mode == "span" and (
            isinstance(self.span_windows, bool)
            or not isinstance(self.span_windows, int)
            or self.span_windows < 1
        ):
            raise ValueError(
                f"TrainConfig.span_windows={self.span_windows!r}: span mode needs an int >= 1"
            )
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)}: expected >= 1")
        if self.lr <= 0:
            raise ValueError(f"TrainConfig.lr={self.lr}: expected > 0")

    @classmethod
    def from_section(cls, section: dict[str, Any]) -> TrainConfig:
        """Build from a validated ``train`` section (ignores keys that are not optimiser settings)."""
        names = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in section.items() if k in names})


@dataclass
class EpochMetrics:
    """What one epoch produced; a row of :attr:`Trainer.history`."""

    epoch: int
    train_loss: float
    train_acc: float
    val_acc: float | None
    lr: float
    seconds: float
    n_batches: int
    n_windows: int


@dataclass
class _State:
    epoch: int = 0  # epochs completed
    best_val: float = -math.inf
    best_state: dict | None = None
    bad_epochs: int = 0
    history: list[dict] = field(default_factory=list)


class Trainer:
    """Adam training of a :mod:`robustemg.models` model with checkpoints and early stopping.

    Parameters
    ----------
    model : Decoder
        A model with ``forward``, ``forward_windows`` and ``loss`` (cross-entropy
        for :class:`~robustemg.models.CNN3D`, margin loss for
        :class:`~robustemg.models.CapsNet3D`).
    config : TrainConfig
    window_samples, step_samples : int
        Window geometry (used by sequence mode and for validation).
    checkpoint_path : path-like, optional
        Written after every epoch (model, optimiser, scheduler, epoch, history,
        early-stopping state, RNG state); :meth:`fit` resumes from it when it exists
        and ``resume=True``.
    callbacks : iterable of callables
        Each is called as ``callback(metrics: EpochMetrics)`` after every epoch
        (MLflow logging, printing...).
    progress : bool
        Show a tqdm bar over epochs (and one over batches).
    """

    def __init__(
        self,
        model: Decoder,
        config: TrainConfig,
        *,
        window_samples: int,
        step_samples: int,
        checkpoint_path: str | os.PathLike | None = None,
        callbacks: Iterable[Callable[[EpochMetrics], None]] = (),
        progress: bool = True,
    ) -> None:
        self.config = config
        self.device = resolve_device(config.device)
        self.model = model.to(self.device)
        self.window_samples = int(window_samples)
        self.step_samples = int(step_samples)
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
        self.callbacks = list(callbacks)
        self.progress = progress
        self.amp = (self.device.type == "cuda") if config.amp is None else bool(config.amp)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay
        )
        self.scheduler = (
            torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=config.lr_decay)
            if config.lr_decay is not None
            else None
        )
        self._state = _State()

    # ------------------------------------------------------------------ public
    @property
    def history(self) -> pd.DataFrame:
        """One row per completed epoch (columns of :class:`EpochMetrics`)."""
        return pd.DataFrame(self._state.history, columns=list(EpochMetrics.__dataclass_fields__))

    def fit(self, train_loader: Any, val_loader: Any | None = None, *, resume: bool = True) -> pd.DataFrame:
        """Train for ``config.epochs`` epochs (or until early stopping).

        Parameters
        ----------
        train_loader : robustemg.training.datasets.BatchLoader
            Yields ``(x, y)``: windows mode ``x (B, n_grids, window_samples, p, q)``,
            ``y (B,)``; sequence mode ``x (B, n_grids, n_samples, p, q)``,
            ``y (B, n_windows)``; span mode ``x (B, n_grids, span_samples, p, q)``,
            ``y (B, span_windows)``. Must have ``set_epoch(epoch)``.
        val_loader : BatchLoader, optional
            Segment batches (sequence layout) of whole validation repetitions.
        resume : bool
            Continue from ``checkpoint_path`` if it exists.

        Returns
        -------
        pandas.DataFrame
            :attr:`history`.
        """
        if self.config.patience is not None and val_loader is None:
            raise ValueError("TrainConfig.patience is set but no val_loader was given")
        if resume and self.checkpoint_path is not None and self.checkpoint_path.exists():
            self.load_checkpoint(self.checkpoint_path)

        from tqdm.auto import tqdm

        epochs = range(self._state.epoch, self.config.epochs)
        bar = tqdm(epochs, desc="epochs", unit="epoch", disable=not self.progress, mininterval=1.0)
        for epoch in bar:
            metrics = self._run_epoch(epoch, train_loader, val_loader)
            self._state.history.append(asdict(metrics))
            self._state.epoch = epoch + 1
            stop = self._early_stopping(metrics)
            if self.scheduler is not None:
                self.scheduler.step()
            if self.checkpoint_path is not None:
                self.save_checkpoint(self.checkpoint_path)
            for callback in self.callbacks:
                callback(metrics)
            bar.set_postfix(
                loss=f"{metrics.train_loss:.3f}",
                acc=f"{metrics.train_acc:.3f}",
                val=("-" if metrics.val_acc is None else f"{metrics.val_acc:.3f}"),
            )
            if stop:
                break
        bar.close()
        if self._state.best_state is not None:
            # Early stopping keeps the weights of the best validation epoch.
            self.model.load_state_dict(self._state.best_state)
        return self.history

    # --------------------------------------------------------------- internals
    def _autocast(self):
        if self.amp:
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return torch.autocast(device_type=self.device.type, enabled=False)

    def _scores(self, x: torch.Tensor) -> torch.Tensor:
        """Scores, shape ``(B, n_outputs)`` or ``(B, n_windows, n_outputs)``."""
        if self.config.mode == "windows" or x.shape[2] == self.window_samples:
            return self.model(x)
        return self.model.forward_windows(x, self.window_samples, self.step_samples)

    def _run_epoch(self, epoch: int, loader: Any, val_loader: Any | None) -> EpochMetrics:
        from tqdm.auto import tqdm

        start = time.perf_counter()
        loader.set_epoch(epoch)
        self.model.train()
        total_loss = torch.zeros((), device=self.device, dtype=torch.float64)
        correct = torch.zeros((), device=self.device, dtype=torch.int64)
        n_windows = 0
        n_batches = 0
        lr = self.optimizer.param_groups[0]["lr"]
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            torch.manual_seed(_epoch_seed(self.config.seed, epoch))
            batches = tqdm(
                loader, desc=f"epoch {epoch + 1}", leave=False, disable=not self.progress,
                mininterval=1.0,
            )
            for x, y in batches:
                if self.config.mode == "span" and (y.ndim != 2 or y.shape[1] != self.config.span_windows):
                    raise ValueError(
                        f"span mode with train.span_windows={self.config.span_windows}: the loader "
                        f"gave labels of shape {tuple(y.shape)}; expected (batch, "
                        f"{self.config.span_windows}) from a SpanDataset of that many windows"
                    )
                x = x.to(self.device, non_blocking=True)
                y = y.to(self.device, non_blocking=True)
                with self._autocast():
                    scores = self._scores(x)
                scores = scores.float().reshape(-1, scores.shape[-1])  # (B * n_windows, n_outputs)
                target = y.reshape(-1)  # (B * n_windows,)
                loss = self.model.loss(scores, target)
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"training loss became {loss.item()} at epoch {epoch + 1}, batch {n_batches + 1}; "
                        f"try a lower train.lr (now {lr})"
                    )
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                total_loss += loss.detach().double() * target.numel()
                correct += (scores.argmax(dim=1) == target).sum()
                n_windows += target.numel()
                n_batches += 1
        if n_batches == 0:
            raise ValueError("the training loader yielded no batch: is the training set empty?")
        val_acc = self.accuracy(val_loader) if val_loader is not None else None
        return EpochMetrics(
            epoch=epoch + 1,
            train_loss=float(total_loss.item() / n_windows),
            train_acc=float(correct.item() / n_windows),
            val_acc=val_acc,
            lr=float(lr),
            seconds=time.perf_counter() - start,
            n_batches=n_batches,
            n_windows=n_windows,
        )

    @torch.inference_mode()
    def accuracy(self, loader: Any) -> float:
        """Window accuracy of the current model over a loader's batches (eval mode)."""
        was_training = self.model.training
        self.model.eval()
        correct = 0
        total = 0
        for x, y in loader:
            x = x.to(self.device)
            y = y.to(self.device)
            if x.shape[2] == self.window_samples:
                scores = self.model(x)
            else:
                scores = self.model.forward_windows(x, self.window_samples, self.step_samples)
            pred = scores.argmax(dim=-1)
            correct += int((pred == y).sum())
            total += y.numel()
        self.model.train(was_training)
        if total == 0:
            raise ValueError("the validation loader yielded no window")
        return correct / total

    def _early_stopping(self, metrics: EpochMetrics) -> bool:
        if metrics.val_acc is None:
            return False
        state = self._state
        if metrics.val_acc > state.best_val:
            state.best_val = metrics.val_acc
            state.best_state = copy.deepcopy(self.model.state_dict())
            state.bad_epochs = 0
            return False
        state.bad_epochs += 1
        return self.config.patience is not None and state.bad_epochs >= self.config.patience

    # ------------------------------------------------------------ checkpoints
    def save_checkpoint(self, path: str | os.PathLike) -> None:
        """Everything :meth:`load_checkpoint` needs to continue exactly; written atomically.

        The random state is not a snapshot of torch's global generator: every
        epoch reseeds a forked generator from ``(config.seed, epoch)``, so the
        stored seed and epoch counter determine it exactly.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": None if self.scheduler is None else self.scheduler.state_dict(),
            "epoch": self._state.epoch,
            "best_val": self._state.best_val,
            "best_state": self._state.best_state,
            "bad_epochs": self._state.bad_epochs,
            "history": self._state.history,
            "config": asdict(self.config),
        }
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(payload, tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a truncated checkpoint

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Restore model, optimiser, scheduler, epoch counter, history and early-stopping state."""
        payload = torch.load(Path(path), map_location=self.device, weights_only=False)
        saved = payload.get("config", {})
        for key in ("mode", "batch_size", "seed", "lr", "span_windows"):
            if key == "span_windows" and self.config.mode != "span":
                continue  # ignored outside span mode
            if key in saved and saved[key] != getattr(self.config, key):
                raise ValueError(
                    f"checkpoint {path} was written with train.{key}={saved[key]!r}, "
                    f"but this run has {getattr(self.config, key)!r}; delete it to start afresh"
                )
        self.model.load_state_dict(payload["model"])
        self.optimizer.load_state_dict(payload["optimizer"])
        if self.scheduler is not None and payload["scheduler"] is not None:
            self.scheduler.load_state_dict(payload["scheduler"])
        self._state = _State(
            epoch=payload["epoch"],
            best_val=payload["best_val"],
            best_state=payload["best_state"],
            bad_epochs=payload["bad_epochs"],
            history=list(payload["history"]),
        )


def _epoch_seed(seed: int, epoch: int) -> int:
    """A 63-bit seed for one epoch, derived with numpy's SeedSequence (well mixed)."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1, dtype=np.uint64)[0] >> 1)
