"""Training on realistic contact faults: the settings and the pool of the ``faults`` augmentations.

The paper trains on zeroed channels. Here a training item may instead see
contacts that really fail (:mod:`robustemg.faults.injection`: hum, motion
bursts, saturation, noise, a flat or intermittent contact, a gel bridge),
injected where the fault protocol injects them (the raw contact signal where
it exists, through the derivation where only channels do) and then
preprocessed like any recording (band-pass with the context, the training
z-score, rectified for the networks).

How it is paid for: a pool, drawn once per run
-----------------------------------------------
Faults live in the raw (mV) domain and the band-pass is not an operation on
the prepared, rectified arrays, so a fault cannot be injected exactly into a
prepared item (the rectification has lost the sign the filtered fault adds
to). Faulting and filtering every item as it is drawn would cost a band-pass
of a whole segment with its context per item, many times the forward pass of
the demo's narrow networks. So :func:`build_fault_pool` faults and prepares
``pool`` copies of every training segment once, before training (each copy of
each segment its own type, rate, contacts and seed), and the dataset reads a
drawn item from the pool instead of from the clean array: per epoch the cost
is one extra gather for the faulted items of a batch, no filtering
(:class:`robustemg.augmentation.faults.FaultPool`). The pool
holds ``pool`` prepared copies of the training set, so with the default
``pool: 1`` the training arrays take at most 2 times the clean prepared ones
(bench/bench_fault_augment.py measures time and memory). Channels the fault does not
reach are copied from the clean prepared segment, so a faulted copy differs
from the clean one exactly on the affected channels.

Which items, which faults
-------------------------
Each item (copy, segment, offset, window) of each epoch is faulted with
``probability``, and reads then one of its segment's ``pool`` copies; the draw
is a counter hash of (seed, epoch, item), like the online masks, so a batch's
draw does not depend on batch order and a resumed run sees the same. A pool
copy's types and rates are stratified over the copies (every type in
proportion to its weight, so the demo's 24 segments hold them all), its contacts a ring-stratified mask of the whole grid(s) (the
electrodes beyond the patch are contacts too, and through a derivation they
reach the patch's edge) at a rate drawn uniformly from ``rates`` (those of the
combined augmentation, 10-75 %), shared by the grids or one per grid as
``augment.mask_grids`` says; its type is drawn from the mix ``types`` with
``weights`` (held-out types removed), its amplitudes from ``ranges``
(:class:`robustemg.faults.injection.FaultRanges`).

``faults`` is the clean copy with faulted items; ``faults+combined`` is the
combined augmentation's 25 copies where a faulted item reads its faulted copy
without its copy's zero mask, so every item carries one kind of failure:
zeros (the paper's) or a realistic fault.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..augmentation.faults import FaultPool
from ..augmentation.masks import MASK_GRIDS, TRAIN_RATES, ring_masks
from ..core.validation import ValidationError, check_int, check_option, check_range
from .injection import CONTACT_FAULTS, FaultRanges, fault_types, inject_fault

__all__ = [
    "FAULT_AUGMENT_DEFAULTS",
    "FaultAugmentSettings",
    "build_fault_pool",
    "describe",
    "resolve_fault_settings",
]

#: The keys of ``augment.faults`` and their defaults (``weights`` None: equal weights).
FAULT_AUGMENT_DEFAULTS: dict[str, Any] = {
    "types": list(CONTACT_FAULTS),
    "weights": None,
    "probability": 0.5,
    "rates": list(TRAIN_RATES),
    "held_out": [],
    "ranges": {},
    "pool": 1,
    "seed": 0,
}
#: The most pool copies a run may ask for: each is one prepared copy of the training set.
MAX_POOL = 8
_KEY = "augment.faults"


def resolve_fault_settings(section: Mapping[str, Any] | None) -> dict[str, Any]:
    """``augment.faults`` with its defaults filled in (a new dict; unknown keys raise ValidationError)."""
    section = {} if section is None else section
    if not isinstance(section, Mapping):
        raise ValidationError(f"'{_KEY}' = {section!r}: expected a mapping of {sorted(FAULT_AUGMENT_DEFAULTS)}")
    unknown = sorted(set(section) - set(FAULT_AUGMENT_DEFAULTS))
    if unknown:
        raise ValidationError(
            f"'{_KEY}' has unknown key(s) {unknown}; valid keys: {', '.join(FAULT_AUGMENT_DEFAULTS)}"
        )
    out = {k: (list(v) if isinstance(v, list) else v) for k, v in FAULT_AUGMENT_DEFAULTS.items()}
    out.update({k: v for k, v in section.items()})
    return out


@dataclass(frozen=True)
class FaultAugmentSettings:
    """The checked ``augment.faults`` section.

    Attributes
    ----------
    types : tuple of str
        The mix: registered fault types (:func:`robustemg.faults.injection.fault_types`).
    weights : tuple of float, shape (len(types),)
        Relative weight of each type (normalised over the trained types).
    probability : float
        Chance that a training item is faulted, in [0, 1].
    rates : tuple of float
        Contact rates a pool copy's rate is drawn from, uniformly, each in (0, 1).
    held_out : tuple of str
        Types of the mix left out of training (the fault protocol still tests them).
    ranges : FaultRanges
        The fault parameters' ranges.
    pool : int
        Faulted copies of each training segment (1..:data:`MAX_POOL`).
    seed : int
        Seed of the pool and of the per-item draws.
    """

    types: tuple[str, ...]
    weights: tuple[float, ...]
    probability: float
    rates: tuple[float, ...]
    held_out: tuple[str, ...] = ()
    ranges: FaultRanges = field(default_factory=FaultRanges)
    pool: int = 1
    seed: int = 0

    @classmethod
    def from_config(cls, section: Mapping[str, Any] | None) -> FaultAugmentSettings:
        """Parse and check ``augment.faults`` (missing keys take :data:`FAULT_AUGMENT_DEFAULTS`).

        Raises
        ------
        ValidationError
            One line naming the key: an unknown type in the mix, weights of the wrong
            length, negative or not summing to a positive number (over the trained types),
            a held-out type not in the mix, a probability outside [0, 1], ...
        """
        s = resolve_fault_settings(section)
        types = s["types"]
        if not isinstance(types, list) or not types:
            raise ValidationError(f"'{_KEY}.types' = {types!r}: expected a non-empty list of fault types "
                                  f"from {list(fault_types())}")
        for i, name in enumerate(types):
            check_option(f"{_KEY}.types[{i}]", name, fault_types())
        if len(set(types)) != len(types):
            raise ValidationError(f"'{_KEY}.types' = {types!r}: lists a type more than once")
        weights = s["weights"]
        if weights is None:
            weights = [1.0] * len(types)
        if not isinstance(weights, list) or len(weights) != len(types):
            raise ValidationError(f"'{_KEY}.weights' = {weights!r}: expected a list of {len(types)} numbers, "
                                  f"one per type of '{_KEY}.types'")
        for i, w in enumerate(weights):
            check_range(f"{_KEY}.weights[{i}]", w, 0.0)
        held_out = s["held_out"]
        if not isinstance(held_out, list):
            raise ValidationError(f"'{_KEY}.held_out' = {held_out!r}: expected a list of types of '{_KEY}.types'")
        for i, name in enumerate(held_out):
            if name not in types:
                raise ValidationError(f"'{_KEY}.held_out[{i}]' = {name!r}: not in the mix; expected one of "
                                      f"'{_KEY}.types' {types}")
        trained = sum(float(w) for t, w in zip(types, weights, strict=True) if t not in held_out)
        if not trained > 0:
            raise ValidationError(
                f"'{_KEY}.weights' = {weights!r}: the weights of the trained types "
                f"{[t for t in types if t not in held_out]} sum to {trained:g}; expected a positive sum"
            )
        probability = check_range(f"{_KEY}.probability", s["probability"], 0.0, 1.0)
        rates = s["rates"]
        if not isinstance(rates, list) or not rates:
            raise ValidationError(f"'{_KEY}.rates' = {rates!r}: expected a non-empty list of contact rates in (0, 1)")
        for i, r in enumerate(rates):
            check_range(f"{_KEY}.rates[{i}]", r, 0.0, 1.0, low_inclusive=False, high_inclusive=False)
        try:
            ranges = FaultRanges.from_dict(s["ranges"], name=f"'{_KEY}.ranges'")
        except (TypeError, ValueError) as err:
            raise ValidationError(f"'{_KEY}.ranges': {err}") from None
        pool = check_int(f"{_KEY}.pool", s["pool"], 1, MAX_POOL)
        seed = check_int(f"{_KEY}.seed", s["seed"], 0, 2**32 - 1)
        return cls(tuple(types), tuple(float(w) for w in weights), float(probability),
                   tuple(float(r) for r in rates), tuple(held_out), ranges, pool, seed)

    @property
    def trained_types(self) -> tuple[str, ...]:
        """The types training draws from: the mix less the held-out ones."""
        return tuple(t for t in self.types if t not in self.held_out)

    @property
    def trained_weights(self) -> np.ndarray:
        """Probabilities of :attr:`trained_types`, float64 ``(n_trained,)``, summing to 1."""
        w = np.array([w for t, w in zip(self.types, self.weights, strict=True) if t not in self.held_out])
        return w / w.sum()


def _grid_mask(rng: np.random.Generator, rate: float, n_grids: int, shape: tuple[int, int],
               mask_grids: str) -> np.ndarray:
    """Ring-stratified contacts of the whole grid(s) at ``rate``, bool ``(n_grids, rows, cols)``."""
    if mask_grids == "shared":
        return np.broadcast_to(ring_masks(rate, 1, rng, shape), (n_grids, *shape)).copy()
    return ring_masks(rate, n_grids, rng, shape)


def _stratified(rng: np.random.Generator, probs: np.ndarray, n: int) -> np.ndarray:
    """``n`` draws of ``range(len(probs))`` in the proportions ``probs``, shuffled: int64 ``(n,)``.

    Each value gets ``floor(p * n)`` draws and the largest remainders one more, so
    a small pool (the demo has 24 training segments) still holds every type and
    rate in proportion, where i.i.d. draws would leave some out.
    """
    share = np.asarray(probs, dtype=np.float64) * n
    counts = np.floor(share).astype(np.int64)
    order = np.argsort(-(share - counts), kind="stable")
    counts[order[: n - counts.sum()]] += 1
    return rng.permutation(np.repeat(np.arange(len(probs)), counts))


def build_fault_pool(
    raw: Any,
    clean: np.ndarray,
    settings: FaultAugmentSettings,
    *,
    mean: np.ndarray,
    std: np.ndarray,
    filter_kwargs: Mapping[str, Any],
    rectified: bool,
    mask_grids: str = "shared",
    derivation: np.ndarray | None = None,
    contacts: np.ndarray | None = None,
) -> FaultPool:
    """Fault and prepare ``settings.pool`` copies of every training segment.

    Parameters
    ----------
    raw : robustemg.data.Segments
        The raw training segments (mV) with their context, ``emg`` (S, G, ctx + T + ctx, rows, cols),
        in the order of ``clean``.
    clean : ndarray of float32, shape (S, G, T, rows, cols)
        The same segments prepared (what the dataset reads for clean items).
    settings : FaultAugmentSettings
    mean, std : ndarray of float32, shape (G, rows, cols)
        The run's z-score statistics (fitted on the training repetitions).
    filter_kwargs : mapping
        The run's band-pass (:attr:`robustemg.preprocessing.prepare.PreparedSubject.filter_kwargs`).
    rectified : bool
        Whether ``clean`` is rectified (the networks) or signed (the LDA).
    mask_grids : {"shared", "independent"}
        One contact mask for all grids, or one per grid.
    derivation : ndarray, shape (n, n), optional
        The recording's contact->channel matrix (None: monopolar).
    contacts : ndarray, shape of ``raw.emg``, optional
        The monopolar contacts behind a differential ``raw`` (the simulator).

    Returns
    -------
    FaultPool

    Notes
    -----
    The entries' types and rates are stratified (:func:`_stratified`: every type
    in proportion to its weight, every rate equally often), shuffled over the
    entries by ``SeedSequence([seed])``; entry (slot, segment) then draws its
    contacts and its fault's seed from ``SeedSequence([seed, slot, segment])``.
    """
    from ..preprocessing.prepare import apply_zscore, bandpass

    if mask_grids not in MASK_GRIDS:
        raise ValueError(f"mask_grids={mask_grids!r}: expected one of {MASK_GRIDS}")
    n_seg, n_grids, _, rows, cols = raw.emg.shape
    if clean.shape[:2] != (n_seg, n_grids) or clean.shape[-2:] != (rows, cols):
        raise ValueError(f"clean: shape {clean.shape} does not match the raw segments {raw.emg.shape}")
    if contacts is not None and np.shape(contacts) != raw.emg.shape:
        raise ValueError(f"contacts: shape {np.shape(contacts)}, expected raw.emg's {raw.emg.shape}")
    types, probs = settings.trained_types, settings.trained_weights
    n_slots = settings.pool
    out = np.empty((n_slots * n_seg, *clean.shape[1:]), dtype=np.float32)
    fault = np.empty((n_slots, n_seg), dtype=object)
    rate = np.empty((n_slots, n_seg))
    faulty = np.zeros((n_slots, n_seg, n_grids, rows, cols), dtype=bool)
    affected = np.zeros_like(faulty)
    seeds = np.zeros((n_slots, n_seg), dtype=np.uint64)
    params: list[list[dict]] = [[{} for _ in range(n_seg)] for _ in range(n_slots)]
    ctx = raw.context_samples
    plan = np.random.default_rng(np.random.SeedSequence([settings.seed]))
    type_of = _stratified(plan, probs, n_slots * n_seg).reshape(n_slots, n_seg)
    n_rates = len(settings.rates)
    rate_of = _stratified(plan, np.full(n_rates, 1.0 / n_rates), n_slots * n_seg).reshape(n_slots, n_seg)
    for k in range(n_slots):
        for s in range(n_seg):
            rng = np.random.default_rng(np.random.SeedSequence([settings.seed, k, s]))
            r = float(settings.rates[rate_of[k, s]])
            mask = _grid_mask(rng, r, n_grids, (rows, cols), mask_grids)
            name = types[type_of[k, s]]
            seed = int(rng.integers(2**63))
            faulted = inject_fault(
                raw.emg[s : s + 1], name, mask, fs=raw.fs, seed=seed, ranges=settings.ranges,
                derivation=derivation, contacts=None if contacts is None else contacts[s : s + 1],
            )
            row = out[k * n_seg + s]
            row[...] = clean[s]
            hit = faulted.affected  # (G, rows, cols)
            if name == "zero":
                z = np.zeros_like(clean[s])  # the paper's dropout acts after preprocessing
            else:
                z = apply_zscore(bandpass(faulted.emg, raw.fs, **filter_kwargs, crop_samples=ctx), mean, std)[0]
                if rectified:
                    np.abs(z, out=z)
            # Only the affected channels change: the others stay the clean prepared ones bit for bit.
            sel = np.broadcast_to(hit[:, None], row.shape)
            row[sel] = z[sel]
            fault[k, s], rate[k, s], seeds[k, s] = name, r, seed
            faulty[k, s], affected[k, s], params[k][s] = faulted.contacts, hit, faulted.params
    out.setflags(write=False)
    return FaultPool(out, fault, rate, faulty, affected, params, seeds, settings.probability, settings.seed)


def describe(settings: FaultAugmentSettings) -> str:
    """One line for logs: the trained mix with its weights, the probability, the rates and the pool."""
    mix = ", ".join(f"{t} {w:.2f}" for t, w in zip(settings.trained_types, settings.trained_weights, strict=True))
    held = f"; held out {list(settings.held_out)}" if settings.held_out else ""
    return (f"faults on {settings.probability:.0%} of items at rates {list(settings.rates)}: {mix}{held}; "
            f"pool {settings.pool}")
