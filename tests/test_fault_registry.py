"""The fault models' outputs pinned, and the registry that holds them.

The SHA-256 digests below were computed by running ``inject_fault`` as it was
before the fault models became a registry (commit 0b48825, the ``elif`` per
type): the registry must draw the same random numbers in the same order, so
every fault type gives the same output, monopolar, differential with and without
the contacts, and with no faulty contact at all. The refactor was checked on the
exact bytes; the digests kept here hash the values rounded to 1e-6 (``_stable``),
so that another CPU's last bits do not fail them.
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
    ("zero", "monopolar"): "081a4c2be0dec9d40f57d5700418f3aed86e28ae108b3b9b6ae19d4896755560",
    ("zero", "differential"): "f767ce46821ad8aef1c37a2cfe7ce41c51c2ba18f49471591af50bc73b5a3eb3",
    ("zero", "contacts"): "f767ce46821ad8aef1c37a2cfe7ce41c51c2ba18f49471591af50bc73b5a3eb3",
    ("flat", "monopolar"): "def153ffbb7c2600e304164cd7745c7f4129a872e35cc4a68951a97743e23e03",
    ("flat", "differential"): "89d6af1cf780298ee9ea720ed445028dcb4a659ab6057531972c376cb542b6cf",
    ("flat", "contacts"): "b6ee10d0087e4bd47cbe2b3951e99797d32084d90c373d41a427a7ba3b35d844",
    ("powerline", "monopolar"): "9717a689448edfeffaaae7adabf0d757bd0dc179ad56d3b9e3a93d2ad8a34acc",
    ("powerline", "differential"): "e134cd52916bdefb41b9d403ced6a928edf6dd8f54420e5af51703490e448469",
    ("powerline", "contacts"): "6d16a9a4b0e8aa83b47f8c47d348fe754fc65768ada95ff8c54f7bc86fbeae34",
    ("saturation", "monopolar"): "e6ea03e3cb4e02efd6648535b739e381b4421cb3f9473aa154604c0a231ae895",
    ("saturation", "differential"): "550df008895905b5c643583fc8c8acd2c55dbd330cac0ce41612052559246697",
    ("saturation", "contacts"): "5fcc15263e41636f5c94a0d381a31b08d713d2128f67329384fd22c892df2bb0",
    ("motion", "monopolar"): "9a204febb58ea7e785cb69df3c70ea6fd8b578196a75a516c905143bc7389f16",
    ("motion", "differential"): "630ca0b90579f8094aec4ab0f1f15640c95dd53b1e6963ea25fa0a59802bbb60",
    ("motion", "contacts"): "9aaedaee4cf967974201b65acd88ec1f6d3ee190a73bd034ca262da1d4ecc2e3",
    ("noise", "monopolar"): "8095337784a5eb18adcb41aa1f7eae7d62d640fea185434c3d98eb289b8cdeb0",
    ("noise", "differential"): "7eb7fa4f084c30fe0966e397730e1f23ac8921bb5088719147cba60f404dd52c",
    ("noise", "contacts"): "6ae676e0de2fc7d053c9d2c0157d61c095bf395ac1216ee64e7f58297834f65c",
    ("intermittent", "monopolar"): "dff57e40f54c9218db0b072410a2c9fbd07db7049b188a5b64f520214e7dd1e0",
    ("intermittent", "differential"): "cccbb8a40cd9249364cf2aad45a10985621af2229e73bf9d9cc3ead0b8a8fe0e",
    ("intermittent", "contacts"): "956b50d2cee8dd3e81e5d8487c6c9d6cff60ffebfe0eb1622d4c135477c25c7f",
    ("bridge", "monopolar"): "d5fc55521538fa035ee655a6d1b461ddf639de8943d356001bbda93c3eb5e63d",
    ("bridge", "differential"): "bb8e4764553fd46a50850f7c0cb7ac0ffc7644aafd49f91f27592cf6db399e3b",
    ("bridge", "contacts"): "ac2023a2d60eed2749a400a9eff75d2bc6f7f0fc8fa07af2d666989967084911",
    ("zero", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("flat", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("powerline", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("saturation", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("motion", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("noise", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("intermittent", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
    ("bridge", "none-faulty"): "b760f726bb79391057be4e687ced337ce01c445915c4a23543d0b8b188bb8569",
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


def _stable(a: np.ndarray) -> np.ndarray:
    """Floats rounded to 1e-6 (in mV: far below any fault's amplitude, far above the last bits).

    numpy's sin/exp and BLAS may differ in the last bits between CPUs (SIMD paths); a
    changed draw or formula moves values by orders of magnitude more than the rounding.
    """
    return np.round(a.astype(np.float64), 6) + 0.0 if np.issubdtype(a.dtype, np.floating) else a


def _digest(out) -> str:
    """SHA-256 over the dtype, shape and (rounded) values of every array of a FaultedSignal, params in order."""
    h = hashlib.sha256()
    for a in (out.emg, out.contacts, out.affected):
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(np.ascontiguousarray(_stable(a)).tobytes())
    for k, v in out.params.items():
        v = np.asarray(v)
        h.update(repr((k, v.dtype.str, v.shape)).encode())
        h.update(np.ascontiguousarray(_stable(v)).tobytes())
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
