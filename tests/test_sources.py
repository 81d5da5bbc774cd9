"""The data-source registry and the array geometry each source declares."""

from __future__ import annotations

import numpy as np
import pytest

from robustemg.data import Segments
from robustemg.data.derivation import derivation_matrix
from robustemg.data.geometry import DATABASE_GEOMETRY, ArrayGeometry
from robustemg.sources import Source, UnknownSourceError, get_source, register_source, source_names


def test_registry_holds_the_built_in_sources():
    assert source_names()[:2] == ("database", "synthetic")
    for name in source_names():
        source = get_source(name)
        assert isinstance(source, Source) and source.name == name and source.description
    with pytest.raises(UnknownSourceError, match=r"data source 'nope': expected one of \['database', 'synthetic'"):
        get_source("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_source(type("Other", (Source,), {"name": "database", "description": "x"})())
    with pytest.raises(ValueError, match="non-empty name"):
        register_source(Source())


def test_database_geometry_is_the_papers():
    g = get_source("database").geometry({})
    assert g is DATABASE_GEOMETRY
    assert (g.n_grids, g.rows, g.cols, g.fs, g.recording) == (2, 8, 8, 2048.0, "differential")
    assert g.grid_names == ("extensors", "flexors") and g.channel_order == "column-major"
    assert g.n_channels == 128 and g.contacts_per_channel == 2
    np.testing.assert_array_equal(g.derivation(), derivation_matrix(2, "column-major"))
    assert get_source("database").subjects({}) == tuple(range(1, 21))
    assert get_source("database").n_classes({}, np.array([0, 3])) == 65


def test_synthetic_geometry_follows_its_settings():
    source = get_source("synthetic")
    g = source.geometry({"synthetic": {}})
    assert g == DATABASE_GEOMETRY  # the simulator's default is the database's array
    g = source.geometry({"synthetic": {"recording": "monopolar", "fs": 1000}})
    assert (g.recording, g.fs, g.channel_order, g.contacts_per_channel) == ("monopolar", 1000.0, None, 1)
    assert g.derivation() is None
    assert source.n_classes({}, np.array([0, 4, 2])) == 5
    assert "settings of simulate_recording" in source.check_options({"recording": "bipolar"})


def test_geometry_validation_names_the_field():
    ArrayGeometry(1, 16, 4, 1000, "monopolar")
    with pytest.raises(ValueError, match=r"ArrayGeometry.rows=0: expected a positive integer"):
        ArrayGeometry(1, 0, 4, 1000, "monopolar")
    with pytest.raises(ValueError, match=r"ArrayGeometry.fs=-1"):
        ArrayGeometry(1, 16, 4, -1, "monopolar")
    with pytest.raises(ValueError, match=r"ArrayGeometry.recording='bipolar'"):
        ArrayGeometry(1, 16, 4, 1000, "bipolar")
    with pytest.raises(ValueError, match=r"ArrayGeometry.grid_names=\('a', 'b'\): expected 1"):
        ArrayGeometry(1, 16, 4, 1000, "monopolar", ("a", "b"))
    with pytest.raises(ValueError, match="a monopolar recording has no channel order"):
        ArrayGeometry(1, 16, 4, 1000, "monopolar", channel_order="row-major")
    with pytest.raises(ValueError, match=r"channel_order: expected a \(16, 4\) integer table"):
        ArrayGeometry(1, 16, 4, 1000, "differential", channel_order=np.arange(64).reshape(8, 8))
    table = np.arange(64).reshape(4, 16).T  # column-major: channel r + 16 c at (r, c)
    g = ArrayGeometry(1, 16, 4, 1000, "differential", channel_order=table)
    assert hash(g) == hash(ArrayGeometry(1, 16, 4, 1000, "differential", channel_order=table))
    np.testing.assert_array_equal(g.channel_table(), table)
    np.testing.assert_array_equal(
        g.derivation(), ArrayGeometry(1, 16, 4, 1000, "differential").derivation()
    )


def test_segments_carry_and_check_the_geometry():
    g = ArrayGeometry(1, 16, 4, 1000, "monopolar")
    emg = np.zeros((3, 1, 50, 16, 4), np.float32)
    seg = Segments(emg, np.zeros(3, np.int64), np.ones(3, np.int64), 1000.0, "x", geometry=g)
    assert seg.geometry is g and seg.select([0, 1]).geometry is g
    # No geometry given: two 8x8 grids read as the database's array, others as monopolar.
    assert Segments(emg, np.zeros(3, np.int64), np.ones(3, np.int64), 1000.0, "x").geometry == g
    db = Segments(np.zeros((1, 2, 50, 8, 8), np.float32), np.zeros(1, np.int64), np.ones(1, np.int64), 512.0, "y")
    assert db.geometry == DATABASE_GEOMETRY.with_fs(512.0)
    with pytest.raises(ValueError, match=r"Segments.emg: expected shape \(n_segments, n_grids=2, n_samples, 8, 8\)"):
        Segments(emg, np.zeros(3, np.int64), np.ones(3, np.int64), 2048.0, "x", geometry=DATABASE_GEOMETRY)
    with pytest.raises(ValueError, match="contradicts Segments.geometry.fs"):
        Segments(emg, np.zeros(3, np.int64), np.ones(3, np.int64), 2000.0, "x", geometry=g)
