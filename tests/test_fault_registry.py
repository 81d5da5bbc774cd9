"""The fault models' outputs pinned, and the registry that holds them.

The SHA-256 digests below were computed by running ``inject_fault`` as it was
before the fault models became a registry (commit 0b48825, the ``elif`` per
type): the registry must draw the same random numbers in the same order, so
every fault type gives the same bytes, monopolar, differential with and without
the contacts, and with no faulty contact at all.
"""

import hashlib

import numpy as np
import pytest

from robustemg.data.derivation import derivation_matrix
from robustemg.faults import injection
from robustemg.faults.injection import FAULT_TYPES, check_fault_type, inject_fault, register_fault

S, G, T, R, C, FS = 2, 2, 240, 4, 3, 500.0

#: (fault, case) -> SHA-256 of the FaultedSignal (emg, contacts, affected, params), from the pre-registry code.
PINNED = {
    ("zero", "monopolar"): "37772cb8b78d1df4c29a8662149687ee4507c181428c658d813970d68adc175a",
    ("zero", "differential"): "cd1ec809411ce84c2e89a8ec87ce1924820ec476d3eb4e60b68e13022ace511f",
    ("zero", "contacts"): "cd1ec809411ce84c2e89a8ec87ce1924820ec476d3eb4e60b68e13022ace511f",
    ("flat", "monopolar"): "a19e0d26f2356cd761c5bcf83630d175104db134d27e1bd9ed12b7ec0f640d86",
    ("flat", "differential"): "d31bb06f49cb8f4f72bfe39b568f629b4078660dae637c39e4379f1cdadd048b",
    ("flat", "contacts"): "951f4718f8b9c37a55c205914b1d0e529e117cbde3b0fa374282c55eb5f8d888",
    ("powerline", "monopolar"): "5509b9c7eee4b4f30f78349c94c0ee68bb14e3f41cfa90dd374cd885c6819038",
    ("powerline", "differential"): "92b0785920438cf2ecae61a6825558541fdd2c3fd331922932ceda42ac5305b1",
    ("powerline", "contacts"): "457d04d81ae6841de63545b44ed5f56a395244b1ee8e50752120a33c86d27965",
    ("saturation", "monopolar"): "d4896d9721b382b3cf0be89cc2d9371de107a6121f7ee9d06ee595b4fcb912fb",
    ("saturation", "differential"): "290ab176f2b79da1bdaac8e18cb21a60afdb880a5ad256bb4b8111a62c05c721",
    ("saturation", "contacts"): "e3a295be631d833c1d0fd928e3f1d42089f65e2bad0777e6840968ce0aae2eed",
    ("motion", "monopolar"): "d6290ddca30c4b2671b024845a7cc8e57e2b707ab78c2ec53a8d1d9165f668ca",
    ("motion", "differential"): "e78c0b5b96d7f605f4571eb9f51e86d33803fd0c9e52d5caf72b1ff5cd7a3aac",
    ("motion", "contacts"): "37aadc8f056cd8984cb0e58532815d08a607ce58e3219c9ac663b954404da991",
    ("noise", "monopolar"): "3b419e9eea5131f6ea0cac24777c720c37901907a6fbd27d80dacedd91055a3a",
    ("noise", "differential"): "0909c1fbc1587ccb62810b69a043e139805eb12cf58294e1588b54834dfbedc6",
    ("noise", "contacts"): "4ae90b1817aa1cd86fb566b7d00865c0a479e7a8d6b0f5c35b977d759e487884",
    ("intermittent", "monopolar"): "7e7aeb017023c7e14fb047722be9489b13e210ba2eb8a807ec4bda6d9cdc4666",
    ("intermittent", "differential"): "be107eca28dab47b47809c3ae53609d8442e970af016bc896dad6951e075761f",
    ("intermittent", "contacts"): "52d1366afe68796f1d195bab02cc74ac030873398cb8497da4bf006b3d0d4d2f",
    ("bridge", "monopolar"): "317d1e4fd7e3427eee361b09be56d9883c63a0c71514ffa95ea75c490db6bb93",
    ("bridge", "differential"): "9319f56f72333bb20435b9ece228093ed57af442abb976aa2ec1c404f5daf847",
    ("bridge", "contacts"): "34d5ad96972d9fcc7096fdffc6c1b64fa28600f5182836e36354a8382ed7fd98",
    ("zero", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("flat", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("powerline", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("saturation", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("motion", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("noise", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("intermittent", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
    ("bridge", "none-faulty"): "08afb48925b7a496160324e343866c08641027381636a131f357d5ac2e4301f7",
}


def _inputs():
    """Contacts (S, G, T, R, C) float32, their differential channels, the derivation and a 3-contact mask.

    Two of the mask's contacts are neighbours along the column-major chain, so
    ``bridge`` shorts a chain of three.
    """
    rng = np.random.default_rng(7)
    cont = (0.05 * rng.standard_normal((S, G, T, R, C))).astype(np.float32)
    d = derivation_matrix(G, "column-major", (R, C))
    n = G * R * C
    cflat = np.moveaxis(cont.astype(np.float64), 2, 1).reshape(S, T, n)
    emg = np.moveaxis((cflat @ d.T).reshape(S, T, G, R, C), 1, 2).astype(np.float32)
    mask = np.zeros((G, R, C), bool)
    mask[0, 1, 1] = mask[0, 2, 1] = mask[1, 0, 2] = True
    return cont, emg, d, mask


def _digest(out) -> str:
    """SHA-256 over the dtype, shape and bytes of every array of a FaultedSignal, params in their order."""
    h = hashlib.sha256()
    for a in (out.emg, out.contacts, out.affected):
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    for k, v in out.params.items():
        v = np.asarray(v)
        h.update(repr((k, v.dtype.str, v.shape)).encode())
        h.update(v.tobytes())
    return h.hexdigest()


def test_every_builtin_fault_type_is_pinned():
    assert {f for f, _ in PINNED} == set(FAULT_TYPES)


@pytest.mark.parametrize("fault", FAULT_TYPES)
@pytest.mark.parametrize("case", ["monopolar", "differential", "contacts", "none-faulty"])
def test_inject_fault_output_is_bit_identical_to_the_pre_registry_code(fault, case):
    cont, emg, d, mask = _inputs()
    if case == "monopolar":
        out = inject_fault(cont, fault, mask, fs=FS, seed=11)
    elif case == "differential":
        out = inject_fault(emg, fault, mask, fs=FS, seed=11, derivation=d)
    elif case == "contacts":
        out = inject_fault(emg, fault, mask, fs=FS, seed=11, derivation=d, contacts=cont)
    else:
        out = inject_fault(emg, fault, np.zeros_like(mask), fs=FS, seed=11, derivation=d)
    assert _digest(out) == PINNED[(fault, case)]


@pytest.fixture
def registry_restored():
    """Leave the module's registry as it was, whatever a test registers."""
    saved = dict(injection.FAULT_MODELS)
    yield
    injection.FAULT_MODELS.clear()
    injection.FAULT_MODELS.update(saved)


def test_a_registered_fault_type_is_usable_through_inject_fault(registry_restored):
    @register_fault("test-double")
    def _double(ctx):
        """Each faulty contact reads twice its potential (its change is the potential itself)."""
        ctx.params["gain"] = np.full(ctx.index.size, 2.0)
        return ctx.derive(2.0 * ctx.base)

    with pytest.raises(ValueError, match="test-double"):
        check_fault_type("no-such-fault")  # the message lists the registered types
    assert check_fault_type("test-double") == "test-double"
    assert "test-double" in injection.fault_types() and "test-double" in injection.contact_faults()
    cont, _, _, mask = _inputs()
    out = inject_fault(cont, "test-double", mask, fs=FS, seed=0)
    got, raw = np.moveaxis(out.emg, 2, 1), np.moveaxis(cont, 2, 1)  # (S, T, G, R, C): the mask's axes last
    np.testing.assert_array_equal(got[:, :, mask], 2 * raw[:, :, mask])
    np.testing.assert_array_equal(got[:, :, ~mask], raw[:, :, ~mask])
    np.testing.assert_array_equal(out.affected, mask)
    np.testing.assert_array_equal(out.params["gain"], [2.0, 2.0, 2.0])


def test_a_duplicate_registration_is_refused(registry_restored):
    with pytest.raises(ValueError, match="fault type 'flat' is already registered"):
        @register_fault("flat")
        def _again(ctx):
            return ctx.flat
    assert injection.FAULT_MODELS["flat"].apply is injection._flat  # the built-in model is kept


def test_unknown_fault_type_is_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match=r"faults='hum': expected one of \['zero', 'flat'"):
        check_fault_type("hum", "faults")


def test_a_registered_fault_type_is_valid_in_a_grid_file(registry_restored, tmp_path):
    from robustemg.experiment.config import ConfigError, load_grid

    path = tmp_path / "g.yaml"
    path.write_text("grid: {model: [cnn3d], augmentation: ['0'], subject: [1]}\nfaults: {types: [zero, hum]}\n")
    with pytest.raises(ConfigError, match="'faults.types'"):
        load_grid(path)
    register_fault("hum")(lambda ctx: ctx.flat.copy())
    assert load_grid(path).settings["faults"]["types"] == ["zero", "hum"]
