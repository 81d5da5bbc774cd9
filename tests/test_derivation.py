"""The single-differential derivation: hand-made 2-grid contacts, the linear map, fault locality."""

from __future__ import annotations

import numpy as np
import pytest

from robustemg.data.derivation import (
    channel_order_table,
    channels_of_contact,
    derivation_matrix,
    differentiate,
)


def hand_made_contacts(n_samples: int = 3) -> np.ndarray:
    """(2 grids, n_samples, 8, 8): every contact its own value, squares so differences differ."""
    x = np.empty((2, n_samples, 8, 8))
    for g in range(2):
        for t in range(n_samples):
            for r in range(8):
                for c in range(8):
                    x[g, t, r, c] = (1000 * g + 10 * r + c) ** 2 / 7.0 + 100_000 * t
    return x


def test_column_major_differences_by_hand():
    x = hand_made_contacts()
    y = differentiate(x)
    for t in range(x.shape[1]):
        for g in range(2):
            for c in range(8):
                for r in range(7):  # down the column
                    assert y[g, t, r, c] == x[g, t, r + 1, c] - x[g, t, r, c]
            for c in range(7):  # the wrap from the bottom of column c to the top of c + 1
                assert y[g, t, 7, c] == x[g, t, 0, c + 1] - x[g, t, 7, c]
        # The extensor grid's last channel takes the flexor grid's first contact.
        assert y[0, t, 7, 7] == x[1, t, 0, 0] - x[0, t, 7, 7]
        # The last grid's last channel wraps to the first grid's first contact.
        assert y[1, t, 7, 7] == x[0, t, 0, 0] - x[1, t, 7, 7]


def test_channel_order_tables():
    cm, rm = channel_order_table(), channel_order_table("row-major")
    assert cm[3, 0] == 3 and cm[0, 1] == 8 and cm[7, 7] == 63  # channel k -> (k % 8, k // 8)
    assert rm[0, 3] == 3 and rm[1, 0] == 8
    for k in range(64):
        assert cm[k % 8, k // 8] == k


def test_row_major_and_custom_order():
    x = hand_made_contacts(2)
    y = differentiate(x, channel_order="row-major")
    assert y[0, 1, 2, 3] == x[0, 1, 2, 4] - x[0, 1, 2, 3]
    assert y[0, 1, 2, 7] == x[0, 1, 3, 0] - x[0, 1, 2, 7]  # row wrap
    # A custom table: the same as column-major, given as numbers.
    table = np.arange(64).reshape(8, 8).T
    np.testing.assert_array_equal(differentiate(x, channel_order=table), differentiate(x))


def test_leading_axes_and_dtype_kept():
    x = np.random.default_rng(0).standard_normal((4, 2, 5, 8, 8)).astype(np.float32)
    y = differentiate(x)
    assert y.shape == x.shape and y.dtype == np.float32
    for i in range(4):
        np.testing.assert_array_equal(y[i], differentiate(x[i]))


@pytest.mark.parametrize("order", ["column-major", "row-major"])
def test_matrix_is_the_same_map(order):
    x = np.random.default_rng(1).standard_normal((2, 6, 8, 8))
    d = derivation_matrix(2, order)
    flat = x.transpose(1, 0, 2, 3).reshape(6, 128)  # (g, t, 8, 8) -> (t, g*64)
    expected = (flat @ d.T).reshape(6, 2, 8, 8).transpose(1, 0, 2, 3)
    np.testing.assert_allclose(differentiate(x, channel_order=order), expected, atol=1e-12)
    # Every row and column: one +1 and one -1; the common mode cancels.
    for m in (d, d.T):
        assert np.all((m == 1).sum(axis=1) == 1) and np.all((m == -1).sum(axis=1) == 1)
    np.testing.assert_allclose(d @ np.ones(128), 0.0)


def test_one_grid_wraps_onto_itself():
    x = hand_made_contacts(1)[:1]
    y = differentiate(x)
    assert y[0, 0, 7, 7] == x[0, 0, 0, 0] - x[0, 0, 7, 7]
    assert derivation_matrix(1).shape == (64, 64)


@pytest.mark.parametrize("contact", [(0, 0, 0), (0, 7, 2), (1, 0, 0), (1, 3, 5), (0, 7, 7)])
def test_fault_at_a_contact_reaches_exactly_its_channels(contact):
    rng = np.random.default_rng(2)
    x = rng.standard_normal((2, 4, 8, 8))
    faulty = x.copy()
    faulty[contact[0], :, contact[1], contact[2]] += 5.0
    change = differentiate(faulty) - differentiate(x)
    expected = np.zeros_like(change)
    shared = channels_of_contact(*contact)
    assert len(shared) == 2
    for g, r, c, sign in shared:
        expected[g, :, r, c] = 5.0 * sign
    np.testing.assert_allclose(change, expected, atol=1e-12)


def test_channels_of_contact_by_hand():
    # Contact (0, 0, 1) is channel index 8: its own channel 8 at (0, 0, 1) and channel 7 at (0, 7, 0).
    assert channels_of_contact(0, 0, 1) == [(0, 0, 1, -1), (0, 7, 0, +1)]
    # The flexor grid's first contact also enters the extensor grid's last channel.
    assert channels_of_contact(1, 0, 0) == [(1, 0, 0, -1), (0, 7, 7, +1)]
    assert channels_of_contact(0, 0, 0) == [(0, 0, 0, -1), (1, 7, 7, +1)]


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="channel_order='snake'"):
        channel_order_table("snake")
    with pytest.raises(ValueError, match="exactly once"):
        channel_order_table(np.zeros((8, 8), dtype=int))
    with pytest.raises(ValueError, match=r"\(rows, cols\) integer table"):
        channel_order_table(np.arange(64))
    with pytest.raises(ValueError, match=r"\(16, 4\) integer table"):
        channel_order_table(np.arange(64).reshape(8, 8), (16, 4))
    with pytest.raises(ValueError, match="contacts: expected shape"):
        differentiate(np.zeros((2, 10, 64)))
    with pytest.raises(ValueError, match="contact \\(2, 0, 0\\)"):
        channels_of_contact(2, 0, 0)
    with pytest.raises(ValueError, match="n_grids=0"):
        derivation_matrix(0)
