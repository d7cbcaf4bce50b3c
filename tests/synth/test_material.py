"""make_material: seeded determinism, metadata, value range, class coverage."""

from __future__ import annotations

import numpy as np
import pytest

import unibtf
from unibtf import Sampling, UnibtfError
from unibtf.sampling import directions_from_degrees
from unibtf.synth import CLASSES, make_material, material_seed


@pytest.fixture(scope="module")
def tiny_sampling() -> Sampling:
    """7 x 7 pairs: the pole and two rings (30 and 75 degrees)."""
    d = directions_from_degrees([0, 30, 30, 30, 75, 75, 75], [0, 0, 120, 240, 60, 180, 300])
    return Sampling.product(d, d, name="tiny7")


def test_classes_are_bonns():
    assert unibtf.synth.CLASSES == ("wood", "wallpaper", "stone", "leather", "felt", "carpet",
                                    "fabric")


def test_spec8_call_returns_a_btf():
    m = unibtf.synth.make_material("fabric", index=3, texels=8, sampling=unibtf.Sampling.rings81())
    assert isinstance(m, unibtf.Btf)
    assert (m.height, m.width) == (8, 8)
    assert m.sampling == Sampling.rings81()
    assert m.abrdf(2, 5).shape == (6561, 3)
    assert m.abrdf(2, 5).dtype == np.float32


def test_same_arguments_give_identical_bytes(tiny_sampling):
    a = make_material("leather", 4, texels=12, sampling=tiny_sampling)
    b = make_material("leather", 4, texels=12, sampling=tiny_sampling)
    assert a.values.tobytes() == b.values.tobytes()
    c = make_material(
        "leather", 4, texels=12, sampling=tiny_sampling, seed=material_seed("leather", 4)
    )
    assert c.values.tobytes() == a.values.tobytes()


def test_different_seeds_and_indices_differ(tiny_sampling):
    a = make_material("stone", 2, texels=12, sampling=tiny_sampling)
    b = make_material("stone", 2, texels=12, sampling=tiny_sampling, seed=7)
    c = make_material("stone", 3, texels=12, sampling=tiny_sampling)
    for other in (b, c):
        rel = np.abs(a.values - other.values).mean() / a.values.mean()
        assert rel > 0.05, rel


def test_metadata_names_class_split_and_seed(tiny_sampling):
    m = make_material("fabric", 12, texels=8, sampling=tiny_sampling)
    md = m.metadata
    assert md.name == "fabric12"
    assert md.material_class == "fabric"
    assert md.split == "validation"
    assert md.source == "procedural"
    assert md.extra["seed"] == material_seed("fabric", 12)
    assert md.extra["parameters"]["weave"] in {"plain", "twill", "twill3", "satin"}
    assert make_material("wood", 5, texels=8, sampling=tiny_sampling).metadata.split == "train"
    assert make_material("wood", 5, texels=8, sampling=tiny_sampling).metadata.name == "wood05"


@pytest.mark.parametrize("material_class", CLASSES)
def test_values_finite_non_negative_and_sensible(material_class, tiny_sampling):
    m = make_material(material_class, 1, texels=16, sampling=tiny_sampling)
    v = m.values
    assert v.shape == (16, 16, len(tiny_sampling), 3)
    assert np.isfinite(v).all()
    assert v.min() >= 0.0
    # frontal light, frontal view: diffuse-ish radiance albedo / pi in a plausible range
    frontal = v[:, :, tiny_sampling.pair_index(0, 0)].mean()
    assert 0.003 < frontal < 30.0, frontal
    assert np.median(v) > 1e-3


def test_coated_classes_reach_hdr_highlights():
    s = Sampling.rings81()
    wood = make_material("wood", 1, texels=8, sampling=s)
    assert wood.values.max() > 5.0  # a sharp varnish highlight at the mirror pair
    assert np.median(wood.values) < 0.2


def test_any_sampling_even_unstructured():
    s = Sampling.rings81().random_subset(count=50, rng=3)
    m = make_material("carpet", 2, texels=8, sampling=s)
    full = make_material("carpet", 2, texels=8, sampling=Sampling.rings81())
    idx = Sampling.rings81().random_subset_indices(count=50, rng=3)
    # the same pairs render the same, up to the sensor noise (1 %)
    np.testing.assert_allclose(m.values, full.values[:, :, idx], rtol=0.08, atol=1e-5)


def test_bad_arguments_are_clear_errors():
    with pytest.raises(UnibtfError, match="unknown material class 'marble'"):
        make_material("marble")
    with pytest.raises(UnibtfError, match=">= 1"):
        make_material("wood", index=0)
    with pytest.raises(UnibtfError, match="unknown source 'blender'"):
        make_material("wood", source="blender")
