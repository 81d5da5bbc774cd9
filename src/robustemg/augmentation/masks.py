"""Electrode dropout masks and electrode shift: pure functions of rates, seeds and offsets.

Everything here is small: a mask is a ``(n_grids, rows, cols)`` boolean array (True =
dropped electrode, zero along the whole recording; the paper: ``(2, 6, 6)``) and a
shift is a ``(row, col)`` offset of a patch inside a grid (the paper: a 6x6 patch
of an 8x8 grid). The datasets in :mod:`robustemg.training.datasets` apply both at access
time, so the augmented input space is never materialised.

A patch shape ``size`` is an int (a square patch, the paper's 6) or ``(rows, cols)``.

Mask rule (docs/design.md, "Dropout masks"): a ``rows`` x ``cols`` patch is split into
concentric rings by each electrode's distance to the patch's border (20, 12 and 4
electrodes for 6x6). A mask at ``rate`` drops ``round-half-up(rate * rows * cols)``
electrodes in total; each ring first gets ``floor(rate * ring_size)`` and the rings
with the largest remainders get one more until the total is reached (ties go to the
outer ring). The electrodes of a ring are chosen uniformly at random.

Shift rule (docs/design.md, "Electrode shift"): the shift offsets are the patch's
centred offset plus and minus one electrode along each axis, kept where they fit
in the grid: nine for a 6x6 patch of an 8x8 grid, three for a 14x4 patch of a 16x4
grid (no room across the columns), one for a patch the size of the grid.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from ..core.names import AUGMENTATIONS
from .counter_hash import GOLDEN, item_keys, mix64, unit_uniform

__all__ = [
    "TEST_RATES",
    "TRAIN_RATES",
    "PATCH_SIZE",
    "GRID_SIZE",
    "MASK_GRIDS",
    "AUGMENTATIONS",
    "ring_index",
    "ring_sizes",
    "ring_counts",
    "n_distinct_masks",
    "ring_masks",
    "MaskBanks",
    "make_mask_banks",
    "shift_offsets",
    "center_offset",
    "default_patch",
    "patch_shape",
    "resolve_patch",
    "resolve_offsets",
    "expand_masks",
    "AugmentationSpec",
    "parse_augmentation",
    "training_masks",
    "OnlineMasks",
]

#: Dropout rates of the test protocol (and the rates "online" draws from, clean included).
TEST_RATES = (0.0, 0.1, 0.25, 0.5, 0.75)
#: Rates whose training masks make up "combined" (the clean copy is added separately).
TRAIN_RATES = (0.1, 0.25, 0.5, 0.75)
#: Side of the electrode patch the paper's models see (the default patch of an 8x8 grid).
PATCH_SIZE = 6
#: Side of one electrode grid in the database (see :mod:`robustemg.data.geometry`).
GRID_SIZE = 8
#: Valid values of ``mask_grids``: one mask for all grids, or one drawn per grid.
MASK_GRIDS = ("shared", "independent")
#: Valid augmentation specs, in the order the paper's tables list them.

# Candidates drawn per round of rejection sampling in make_mask_banks. Fixed (not
# derived from how many masks are still needed) so that the stream of candidates,
# and hence the training bank, is a function of (seed, rate) only.
_BANK_CHUNK = 64
# Rounds of rejection sampling before make_mask_banks gives up; only reachable
# when nearly every distinct mask is requested (coupon collector: ~N ln N draws).
_BANK_MAX_ROUNDS = 10_000


# ----------------------------------------------------------------------------- rings


Size = int | tuple[int, int]


def _positive(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and bool(value >= 1)


def _check_size(size: Size, name: str = "size") -> Size:
    """The canonical patch shape: an int for a square patch, else ``(rows, cols)``."""
    if _positive(size):
        return int(size)  # type: ignore[arg-type]
    if isinstance(size, tuple | list | np.ndarray) and len(size) == 2 and all(_positive(n) for n in size):
        rows, cols = int(size[0]), int(size[1])
        return rows if rows == cols else (rows, cols)
    raise ValueError(f"{name} must be a positive int or a (rows, cols) pair of them, got {size!r}")


def patch_shape(size: Size, name: str = "size") -> tuple[int, int]:
    """``(rows, cols)`` of a patch shape given as an int (square) or a pair."""
    size = _check_size(size, name)
    return (size, size) if isinstance(size, int) else size


def ring_index(size: Size = PATCH_SIZE) -> np.ndarray:
    """Ring of every electrode of a ``rows`` x ``cols`` patch, 0 = outer ring.

    The ring is the electrode's distance to the patch's border, so a
    rectangular patch has ``ceil(min(rows, cols) / 2)`` rings.

    Returns
    -------
    ndarray of int64, shape (rows, cols)
        ``min(r, c, rows - 1 - r, cols - 1 - c)`` for electrode ``[r, c]``.
    """
    rows, cols = patch_shape(size)
    r, c = np.indices((rows, cols))
    return np.minimum(np.minimum(r, c), np.minimum(rows - 1 - r, cols - 1 - c))


def ring_sizes(size: Size = PATCH_SIZE) -> tuple[int, ...]:
    """Electrodes per ring, outer ring first: ``(20, 12, 4)`` for 6x6, ``(32, 24)`` for 14x4."""
    return tuple(int(n) for n in np.bincount(ring_index(size).ravel()))


def _exact_rate(rate: float) -> Fraction:
    """``rate`` as the decimal it prints as, checked to lie in [0, 1).

    Reading ``0.35`` as 35/100 rather than the binary float keeps ``0.35 * 20``
    exactly 7 (the float product is 7.000000000000001, and others land just
    below an integer, which would flip a floor).
    """
    try:
        value = float(rate)
    except (TypeError, ValueError):
        raise ValueError(f"rate must be a number in [0, 1), got {rate!r}") from None
    if not (0.0 <= value < 1.0):  # also rejects NaN
        raise ValueError(f"rate must be in [0, 1), got {rate!r}")
    return Fraction(repr(value))


def ring_counts(rate: float, size: Size = PATCH_SIZE) -> tuple[int, ...]:
    """Electrodes dropped per ring at ``rate``, outer ring first.

    Total ``round-half-up(rate * rows * cols)``; each ring ``floor(rate * ring_size)``,
    then one more to the rings with the largest remainders (ties: outer ring
    first) until the total is reached.

    Parameters
    ----------
    rate : float
        Dropout rate in [0, 1).
    size : int or (int, int)
        Patch shape (6 in the paper: 6x6).

    Returns
    -------
    tuple of int, length n_rings
        For size 6: 0.1 -> (2, 1, 1), 0.25 -> (5, 3, 1), 0.5 -> (10, 6, 2),
        0.75 -> (15, 9, 3).

    Raises
    ------
    ValueError
        If ``rate`` is outside [0, 1) or ``size`` is not a positive int.
    """
    exact = _exact_rate(rate)
    sizes = ring_sizes(size)
    rows, cols = patch_shape(size)
    total = math.floor(exact * rows * cols + Fraction(1, 2))
    shares = [exact * n for n in sizes]
    counts = [math.floor(s) for s in shares]
    # Sorting on (-remainder, ring) gives the largest remainders first and the
    # outer ring first among equal remainders.
    order = sorted(range(len(sizes)), key=lambda k: (-(shares[k] - counts[k]), k))
    # total - sum(counts) <= number of rings with a positive remainder (each
    # remainder is < 1), so no ring gets more than its floor plus one.
    for k in order[: total - sum(counts)]:
        counts[k] += 1
    return tuple(counts)


def n_distinct_masks(rate: float, size: Size = PATCH_SIZE) -> int:
    """How many distinct single-grid masks exist at ``rate``: prod_k C(ring_k, count_k)."""
    return math.prod(
        math.comb(n, k) for n, k in zip(ring_sizes(size), ring_counts(rate, size), strict=True)
    )


def _masks_from_keys(keys: np.ndarray, counts: np.ndarray, size: Size) -> np.ndarray:
    """Drop, in every ring, the electrodes with the smallest keys.

    Parameters
    ----------
    keys : ndarray of float, shape (..., rows * cols)
        One i.i.d. uniform key per electrode (row-major); ranking them gives a
        uniformly random order of the electrodes of each ring.
    counts : ndarray of int, shape (..., n_rings) or (n_rings,)
        Electrodes to drop per ring, broadcast against ``keys``' leading axes.
    size : int or (int, int)
        Patch shape.

    Returns
    -------
    ndarray of bool, shape (..., rows, cols)
    """
    rings = ring_index(size).ravel()
    lead = keys.shape[:-1]
    counts = np.broadcast_to(counts, (*lead, counts.shape[-1]))
    dropped = np.zeros(keys.shape, dtype=bool)
    for k in range(counts.shape[-1]):
        members = np.flatnonzero(rings == k)
        # rank[..., i] = position of member i when the ring's keys are sorted
        order = np.argsort(keys[..., members], axis=-1, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.arange(members.size), axis=-1)
        dropped[..., members] = rank < counts[..., k, None]
    return dropped.reshape(*lead, *patch_shape(size))  # (..., rows*cols) -> (..., rows, cols)


def ring_masks(rate: float, n: int, rng: np.random.Generator, size: Size = PATCH_SIZE) -> np.ndarray:
    """``n`` independent ring-stratified masks at ``rate``.

    Parameters
    ----------
    rate : float
        Dropout rate in [0, 1).
    n : int
        Number of masks (>= 0).
    rng : numpy.random.Generator
        Source of randomness; ``rows * cols * n`` uniforms are drawn from it.
    size : int or (int, int)
        Patch shape.

    Returns
    -------
    ndarray of bool, shape (n, rows, cols)
        True = dropped; exactly ``ring_counts(rate, size)`` per ring.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    counts = np.asarray(ring_counts(rate, size))
    rows, cols = patch_shape(size)
    return _masks_from_keys(rng.random((n, rows * cols)), counts, size)


def _check_mask_grids(mask_grids: str, n_grids: int) -> None:
    if mask_grids not in MASK_GRIDS:
        raise ValueError(f"mask_grids must be one of {MASK_GRIDS}, got {mask_grids!r}")
    if not isinstance(n_grids, int | np.integer) or n_grids < 1:
        raise ValueError(f"n_grids must be a positive int, got {n_grids!r}")


def _rate_key(rate: float) -> int:
    """The integer that keys a rate's generator: rate in units of 0.01 %."""
    return int(round(float(rate) * 10_000))


@dataclass(frozen=True, eq=False)
class MaskBanks:
    """Training and test masks per dropout rate, generated from one seed.

    Attributes
    ----------
    train : dict of float -> ndarray of bool, shape (n_train, n_grids, rows, cols)
        Training masks per rate; pairwise distinct (except at rate 0, where all
        are the empty mask).
    test : dict of float -> ndarray of bool, shape (n_test, n_grids, rows, cols)
        Test masks per rate; pairwise distinct and none equal to a training mask
        of the same rate (except at rate 0).
    seed : int
        The seed the banks were generated from (log it with the run).
    mask_grids : str
        ``"shared"`` (identical masks on every grid) or ``"independent"``.
    n_grids : int
    size : int or (int, int)
        The patch shape: an int for a square patch (the paper's 6), else ``(rows, cols)``.
    """

    train: dict[float, np.ndarray]
    test: dict[float, np.ndarray]
    seed: int
    mask_grids: str = "shared"
    n_grids: int = 2
    size: Size = PATCH_SIZE
    rates: tuple[float, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", _check_size(self.size))
        object.__setattr__(self, "rates", tuple(self.train))

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the patch the masks cover."""
        return patch_shape(self.size)

    def check_patch(self, shape: tuple[int, int], n_grids: int | None = None, *, name: str = "patch") -> None:
        """Raise ValueError unless the banks' masks fit a ``shape`` patch (and ``n_grids`` grids).

        The message names the setting (``augment.patch``) so that banks made for
        one geometry are not applied to another.
        """
        if tuple(shape) != self.shape or (n_grids is not None and n_grids != self.n_grids):
            want = f"{n_grids} x {tuple(shape)}" if n_grids is not None else f"{tuple(shape)}"
            raise ValueError(
                f"mask banks of {self.n_grids} x {self.shape} masks do not fit the {name} "
                f"{want}: make the banks with the run's 'augment.patch' and grids"
            )

    def fingerprint(self) -> str:
        """SHA-256 of the banks (rates, shapes and bits), to log that models share them."""
        digest = hashlib.sha256()
        digest.update(f"{self.seed}|{self.mask_grids}|{self.n_grids}|{self.size}".encode())
        for rate in sorted(self.train):
            for name, bank in (("train", self.train[rate]), ("test", self.test[rate])):
                digest.update(f"|{name}:{rate!r}:{bank.shape}".encode())
                digest.update(np.packbits(bank).tobytes())
        return digest.hexdigest()

    def __repr__(self) -> str:
        shapes = {r: (self.train[r].shape[0], self.test[r].shape[0]) for r in self.train}
        return (
            f"MaskBanks(seed={self.seed}, mask_grids={self.mask_grids!r}, "
            f"n_grids={self.n_grids}, size={self.size}, (n_train, n_test) per rate={shapes})"
        )


def _distinct_stream(
    rate: float, n: int, rng: np.random.Generator, *, n_grids: int, mask_grids: str, size: Size
) -> np.ndarray:
    """The first ``n`` pairwise distinct candidates of the rng's stream of masks.

    Returns
    -------
    ndarray of bool, shape (n, n_grids, rows, cols)
    """
    shape = patch_shape(size)
    out = np.zeros((n, n_grids, *shape), dtype=bool)
    seen: set[bytes] = set()
    filled = 0
    for _ in range(_BANK_MAX_ROUNDS):
        if filled == n:
            return out
        if mask_grids == "shared":
            single = ring_masks(rate, _BANK_CHUNK, rng, size)  # (chunk, rows, cols)
            candidates = np.repeat(single[:, None], n_grids, axis=1)
        else:
            drawn = ring_masks(rate, _BANK_CHUNK * n_grids, rng, size)
            candidates = drawn.reshape(
                _BANK_CHUNK, n_grids, *shape
            )  # (chunk*G, rows, cols) -> (chunk, G, rows, cols)
        for candidate in candidates:
            key = np.packbits(candidate).tobytes()
            if key in seen:
                continue
            seen.add(key)
            out[filled] = candidate
            filled += 1
            if filled == n:
                break
    if filled == n:
        return out
    raise RuntimeError(
        f"rejection sampling found only {filled} of {n} distinct masks at rate {rate} "
        f"after {_BANK_MAX_ROUNDS * _BANK_CHUNK} candidates"
    )


def make_mask_banks(
    rates: Iterable[float],
    n_train: int = 6,
    n_test: int = 30,
    seed: int = 0,
    *,
    mask_grids: str = "shared",
    n_grids: int = 2,
    size: Size = PATCH_SIZE,
) -> MaskBanks:
    """Training and test masks for each rate, independent of which rates are asked for.

    Each rate's masks come from ``np.random.default_rng([seed, round(rate * 10000)])``:
    a stream of candidates from which the first ``n_train`` distinct masks are the
    training bank and the next ``n_test`` distinct ones the test bank. So the same
    seed gives the same bank for a rate whatever order or subset of rates is
    requested, and the training bank does not depend on ``n_test``.

    Parameters
    ----------
    rates : iterable of float
        Dropout rates in [0, 1); duplicates are ignored.
    n_train, n_test : int
        Masks per rate in the training and test banks (paper: 6 and 30).
    seed : int
        Non-negative seed, a run parameter to be logged.
    mask_grids : {"shared", "independent"}
        One mask covering every grid (the paper), or one drawn per grid.
    n_grids : int
        Grids per recording (2 in the database).
    size : int or (int, int)
        Patch shape (the paper: 6, a 6x6 patch).

    Returns
    -------
    MaskBanks
        ``.train[rate]`` bool (n_train, n_grids, rows, cols) and ``.test[rate]``
        bool (n_test, n_grids, rows, cols), read-only. At rate 0 every mask is
        the empty mask.

    Raises
    ------
    ValueError
        If a rate is outside [0, 1), a count is negative, the seed is negative,
        or ``n_train + n_test`` exceeds the number of distinct masks at a rate.
    """
    _check_mask_grids(mask_grids, n_grids)
    size = _check_size(size)
    for name, value in (("n_train", n_train), ("n_test", n_test), ("seed", seed)):
        if not isinstance(value, int | np.integer) or value < 0:
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    rates = tuple(dict.fromkeys(float(r) for r in rates))
    train: dict[float, np.ndarray] = {}
    test: dict[float, np.ndarray] = {}
    for rate in rates:
        per_grid = n_distinct_masks(rate, size)  # also validates the rate
        n_needed = n_train + n_test
        if ring_counts(rate, size) == (0,) * len(ring_sizes(size)):
            # Only the empty mask exists: every mask of both banks is it.
            train[rate] = np.zeros((n_train, n_grids, *patch_shape(size)), dtype=bool)
            test[rate] = np.zeros((n_test, n_grids, *patch_shape(size)), dtype=bool)
        else:
            available = per_grid if mask_grids == "shared" else per_grid**n_grids
            if n_needed > available:
                raise ValueError(
                    f"make_mask_banks: n_train + n_test = {n_train} + {n_test} = {n_needed} "
                    f"distinct masks requested at rate {rate}, but only {available} exist "
                    f"(size={size}, mask_grids={mask_grids!r}, n_grids={n_grids})"
                )
            rng = np.random.default_rng([int(seed), _rate_key(rate)])
            stream = _distinct_stream(
                rate, n_needed, rng, n_grids=n_grids, mask_grids=mask_grids, size=size
            )
            train[rate], test[rate] = stream[:n_train], stream[n_train:]
        # Banks are shared by every model of a grid; freeze them against in-place edits.
        train[rate].setflags(write=False)
        test[rate].setflags(write=False)
    return MaskBanks(
        train=train, test=test, seed=int(seed), mask_grids=mask_grids, n_grids=n_grids, size=size
    )


# ----------------------------------------------------------------------------- shift


def _fit(grid_size: Size, patch_size: Size) -> tuple[tuple[int, int], tuple[int, int]]:
    """``(grid (rows, cols), patch (rows, cols))``, checked that the patch fits the grid."""
    grid = patch_shape(grid_size, "grid_size")
    patch = patch_shape(patch_size, "patch_size")
    if patch[0] > grid[0] or patch[1] > grid[1]:
        raise ValueError(
            f"patch {patch[0]}x{patch[1]} ('augment.patch') does not fit in the "
            f"{grid[0]}x{grid[1]} grid"
        )
    return grid, patch


def default_patch(grid_size: Size) -> tuple[int, int]:
    """The default patch of a grid: each axis longer than 4 electrodes loses one on each side.

    The border left on a long axis is the room for the +/-1 electrode shifts
    (the paper: a 6x6 patch of an 8x8 grid); an axis of 4 or fewer electrodes is
    kept whole (a 16x4 grid gives a 14x4 patch, shifted along the rows only).
    """
    rows, cols = patch_shape(grid_size, "grid_size")
    return (rows - 2 if rows > 4 else rows, cols - 2 if cols > 4 else cols)


def resolve_patch(patch: Size | None, grid_size: Size, name: str = "augment.patch") -> tuple[int, int]:
    """The run's patch ``(rows, cols)``: ``patch`` checked against the grid, or the grid's :func:`default_patch`.

    Raises
    ------
    ValueError
        If ``patch`` is not a positive int or pair, or is larger than the grid
        along an axis; the message names the setting ``name``.
    """
    grid = patch_shape(grid_size, "grid_size")
    if patch is None:
        return default_patch(grid)
    shape = patch_shape(patch, f"'{name}'")
    if shape[0] > grid[0] or shape[1] > grid[1]:
        raise ValueError(
            f"'{name}' = {list(shape)}: the patch is larger than the {grid[0]}x{grid[1]} grid; "
            f"expected at most {list(grid)} (default {list(default_patch(grid))})"
        )
    return shape


def center_offset(grid_size: Size = GRID_SIZE, patch_size: Size = PATCH_SIZE) -> tuple[int, int]:
    """The offset of the centred patch: ``(1, 1)`` for 6x6 in 8x8 (lower one if not exact)."""
    grid, patch = _fit(grid_size, patch_size)
    return ((grid[0] - patch[0]) // 2, (grid[1] - patch[1]) // 2)


def shift_offsets(grid_size: Size = GRID_SIZE, patch_size: Size = PATCH_SIZE) -> list[tuple[int, int]]:
    """The shift offsets: the centred patch moved by -1, 0, +1 electrode per axis, where it fits; row-major.

    Nine offsets for 6x6 patches of an 8x8 grid, ``[(0, 0), (0, 1), (0, 2),
    (1, 0), ..., (2, 2)]``; along an axis with no room the patch does not move
    (a 14x4 patch of a 16x4 grid: ``[(0, 0), (1, 0), (2, 0)]``), with room for
    one electrode it moves once.
    """
    grid, patch = _fit(grid_size, patch_size)
    centre = center_offset(grid, patch)
    axes = [
        [o for o in (centre[k] - 1, centre[k], centre[k] + 1) if 0 <= o <= grid[k] - patch[k]]
        for k in range(2)
    ]
    return [(r, c) for r in axes[0] for c in axes[1]]


def resolve_offsets(
    offsets: str | Sequence[tuple[int, int]] = "all",
    grid_size: Size = GRID_SIZE,
    patch_size: Size = PATCH_SIZE,
) -> list[tuple[int, int]]:
    """``"all"`` (the shift offsets, :func:`shift_offsets`), ``"center"`` or an explicit list of (row, col).

    An explicit offset may be any that keeps the patch inside the grid.

    Raises
    ------
    ValueError
        If the string is unknown, the list is empty, the patch does not fit the
        grid, or an offset leaves the grid (naming it and the valid range).
    """
    grid, patch = _fit(grid_size, patch_size)
    if isinstance(offsets, str):
        if offsets == "all":
            return shift_offsets(grid, patch)
        if offsets in ("center", "centre"):
            return [center_offset(grid, patch)]
        raise ValueError(
            f"offsets must be 'all', 'center' or a list of (row, col), got {offsets!r}"
        )
    resolved = [(int(r), int(c)) for r, c in offsets]
    if not resolved:
        raise ValueError("offsets: expected at least one (row, col) offset, got an empty list")
    span = (grid[0] - patch[0], grid[1] - patch[1])
    bad = [o for o in resolved if not (0 <= o[0] <= span[0] and 0 <= o[1] <= span[1])]
    if bad:
        raise ValueError(
            f"offsets {bad} leave the {grid[0]}x{grid[1]} grid with a {patch[0]}x{patch[1]} "
            f"patch; expected rows 0..{span[0]} and columns 0..{span[1]}"
        )
    return resolved


def expand_masks(masks: np.ndarray, n_grids: int) -> np.ndarray:
    """Masks with an explicit grid axis.

    Parameters
    ----------
    masks : array_like of bool, shape (n, rows, cols), (n, 1, rows, cols) or (n, n_grids, rows, cols)
        A 3-D bank (or a single grid axis) means one mask for every grid.
    n_grids : int

    Returns
    -------
    ndarray of bool, shape (n, n_grids, rows, cols), C-contiguous (a new array).
    """
    masks = np.asarray(masks)
    if masks.dtype != bool:
        raise ValueError(
            f"masks: expected a boolean array (True = dropped), got dtype {masks.dtype}"
        )
    if masks.ndim == 3:
        masks = masks[:, None]  # (n, s, s) -> (n, 1, s, s): the same mask on every grid
    if masks.ndim != 4 or masks.shape[1] not in (1, n_grids):
        raise ValueError(
            f"masks: expected shape (n, rows, cols) or (n, {n_grids}, rows, cols), got {masks.shape}"
        )
    return np.ascontiguousarray(np.broadcast_to(masks, (masks.shape[0], n_grids, *masks.shape[2:])))


# ----------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class AugmentationSpec:
    """What a training run augments with.

    Attributes
    ----------
    name : str
        Canonical spec: one of :data:`AUGMENTATIONS`.
    mask_rates : tuple of float
        Rates whose training-bank masks are added as copies after the clean copy
        (empty for "0" and "online").
    online : bool
        True for "online": every item of every epoch gets a fresh ring mask.
    online_rates : tuple of float
        Rates "online" draws from uniformly (clean included); empty otherwise.
    faults : bool
        True for "faults" and "faults+combined": items may read realistic contact
        faults (:mod:`robustemg.faults.augment`, settings ``augment.faults``).
    """

    name: str
    mask_rates: tuple[float, ...]
    online: bool = False
    online_rates: tuple[float, ...] = ()
    faults: bool = False

    @property
    def bank_rates(self) -> tuple[float, ...]:
        """Rates :func:`make_mask_banks` must cover for this spec."""
        return self.mask_rates


def _rate_name(rate: float) -> str:
    return f"{rate:g}"


def parse_augmentation(spec: str | float) -> AugmentationSpec:
    """Parse ``"0"``, ``"0.1"``, ``"0.25"``, ``"0.5"``, ``"0.75"``, ``"combined"``, ``"online"``,
    ``"faults"``, ``"faults+combined"``.

    Numbers (``0.5``, ``"0.50"``, ``0``) are accepted for the single-rate specs.

    - a rate: the clean copy plus the rate's 6 training masks (7 copies); "0"
      is the unaugmented baseline (the clean copy only).
    - "combined": the clean copy plus the training masks of 10, 25, 50 and 75 %
      (25 copies).
    - "online": one clean-or-masked copy whose mask is drawn afresh per item
      and epoch, at a rate drawn uniformly from :data:`TEST_RATES` (0 included,
      so about a fifth of the items are clean).
    - "faults": the clean copy, each item faulted with a probability by realistic
      contact faults (:mod:`robustemg.faults.augment`).
    - "faults+combined": combined's 25 copies, each item faulted likewise (a
      faulted item reads its faulted copy without its copy's zero mask).

    Raises
    ------
    ValueError
        If ``spec`` is none of these; the message lists the valid specs.
    """
    valid = f"valid specs are {', '.join(repr(a) for a in AUGMENTATIONS)} (or the numbers)"
    if isinstance(spec, str):
        text = spec.strip().lower()
        if text == "combined":
            return AugmentationSpec("combined", TRAIN_RATES)
        if text == "online":
            return AugmentationSpec("online", (), online=True, online_rates=TEST_RATES)
        if text == "faults":
            return AugmentationSpec("faults", (), faults=True)
        if text == "faults+combined":
            return AugmentationSpec("faults+combined", TRAIN_RATES, faults=True)
    elif isinstance(spec, bool) or not isinstance(spec, int | float | np.integer | np.floating):
        raise ValueError(f"augmentation spec must be a string or a number, got {spec!r}; {valid}")
    try:
        rate = float(spec)
    except ValueError:
        raise ValueError(f"unknown augmentation spec {spec!r}; {valid}") from None
    if rate not in TEST_RATES:
        raise ValueError(f"unknown augmentation spec {spec!r}; {valid}")
    return AugmentationSpec(_rate_name(rate), () if rate == 0.0 else (rate,))


def training_masks(spec: str | float | AugmentationSpec, banks: MaskBanks) -> np.ndarray:
    """The mask of every training copy: copy 0 clean, then each rate's training bank.

    Parameters
    ----------
    spec : str, float or AugmentationSpec
        Parsed with :func:`parse_augmentation` if not already a spec.
    banks : MaskBanks
        Must hold every rate in ``spec.mask_rates``.

    Returns
    -------
    ndarray of bool, shape (n_copies, n_grids, rows, cols)
        ``n_copies = 1 + sum(n_train per rate)``: 1 for "0" and "online", 7 for a
        single rate, 25 for "combined" (with 6 training masks per rate).
    """
    if not isinstance(spec, AugmentationSpec):
        spec = parse_augmentation(spec)
    missing = [r for r in spec.mask_rates if r not in banks.train]
    if missing:
        raise ValueError(
            f"augmentation {spec.name!r} needs training masks at rates {missing}; "
            f"the banks hold {banks.rates}"
        )
    clean = np.zeros((1, banks.n_grids, *banks.shape), dtype=bool)
    return np.concatenate([clean, *(banks.train[r] for r in spec.mask_rates)], axis=0)


# ----------------------------------------------------------------------------- online

@dataclass(frozen=True)
class OnlineMasks:
    """A fresh ring mask for every item of every epoch, as a pure function of (seed, epoch, item).

    Each item's rate is drawn uniformly from ``rates`` and its electrodes
    uniformly within each ring (:func:`ring_counts` per ring). Draws come from a
    counter-based hash (splitmix64 of seed, epoch, item and electrode), so a
    batch's masks are computed in one vectorised pass, do not depend on batch
    composition or order, and a resumed run sees the same masks.

    Parameters
    ----------
    rates : tuple of float
        Rates to draw from; :data:`TEST_RATES` (clean included) by default.
    seed : int
        Non-negative seed.
    mask_grids : {"shared", "independent"}
        One mask for every grid, or one per grid.
    size : int or (int, int)
        Patch shape (an int: square).
    """

    rates: tuple[float, ...] = TEST_RATES
    seed: int = 0
    mask_grids: str = "shared"
    size: Size = PATCH_SIZE

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the patch."""
        return patch_shape(self.size)

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", _check_size(self.size))
        object.__setattr__(self, "rates", tuple(float(r) for r in self.rates))
        if not self.rates:
            raise ValueError("OnlineMasks.rates: expected at least one rate, got ()")
        for rate in self.rates:
            ring_counts(rate, self.size)  # validates rate and size
        _check_mask_grids(self.mask_grids, 1)
        if not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"OnlineMasks.seed must be a non-negative int, got {self.seed!r}")

    def _item_keys(self, epoch: int, items: np.ndarray) -> np.ndarray:
        if not isinstance(epoch, int | np.integer) or epoch < 0:
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        items = np.asarray(items, dtype=np.int64)
        if items.size and items.min() < 0:
            raise ValueError(f"items must be non-negative item indices, got min {items.min()}")
        return item_keys(self.seed, epoch, items)  # (n_items,)

    def rate_index(self, epoch: int, items: np.ndarray) -> np.ndarray:
        """Index into ``rates`` of each item's rate, int64 ``(n_items,)``."""
        keys = self._item_keys(epoch, items)
        picks = np.floor(unit_uniform(keys) * len(self.rates)).astype(np.int64)
        return np.minimum(picks, len(self.rates) - 1)

    def masks(self, epoch: int, items: np.ndarray, n_grids: int) -> np.ndarray:
        """Masks of ``items`` at ``epoch``.

        Parameters
        ----------
        epoch : int
        items : array_like of int, shape (n_items,)
            Dataset item indices.
        n_grids : int

        Returns
        -------
        ndarray of bool, shape (n_items, n_grids, rows, cols)
        """
        _check_mask_grids(self.mask_grids, n_grids)
        keys = self._item_keys(epoch, items)
        rate_idx = self.rate_index(epoch, items)
        counts = np.array([ring_counts(r, self.size) for r in self.rates])[rate_idx]  # (n, n_rings)
        n_draw_grids = 1 if self.mask_grids == "shared" else n_grids
        n_cells = self.shape[0] * self.shape[1]
        # Lane 0 picked the rate; lanes 1.. give one key per (grid, electrode).
        lanes = np.arange(1, 1 + n_draw_grids * n_cells, dtype=np.uint64)
        bits = mix64(keys[:, None] ^ (lanes * GOLDEN))  # (n, n_draw_grids * n_cells)
        cell_keys = unit_uniform(bits).reshape(-1, n_draw_grids, n_cells)  # (n, G', rows*cols)
        drawn = _masks_from_keys(cell_keys, counts[:, None, :], self.size)  # (n, G', rows, cols)
        return np.ascontiguousarray(
            np.broadcast_to(drawn, (drawn.shape[0], n_grids, *drawn.shape[2:]))
        )
