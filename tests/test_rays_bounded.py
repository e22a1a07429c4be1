"""Ray sets in bounded memory: constant fields cost nothing, generation in chunks gives the same bits."""

import numpy as np
import pytest

import simt_raycast.rays as rays_mod
from simt_raycast.catalogue import load_scene
from simt_raycast.rays import make_rays, pixel_order


def test_constant_fields_are_stride_zero_views():
    scene = load_scene("bumpy")
    p = make_rays(scene, "primary", 64, 48)
    for f in ("origins", "tmin", "tmax"):
        assert 0 in getattr(p, f).strides and not getattr(p, f).flags.writeable
    assert p.directions.flags.c_contiguous
    b = make_rays(scene, "bounce1", 64, 48)
    assert b.origins.flags.c_contiguous and 0 in b.tmax.strides and np.all(np.isinf(b.tmax))


@pytest.mark.parametrize("kind", ["primary", "ao", "bounce2"])
def test_generation_in_chunks_gives_the_same_rays(kind, monkeypatch):
    scene = load_scene("interior")
    whole = make_rays(scene, kind, 40, 30, order="morton", seed=4, ao_samples=3)
    monkeypatch.setattr(rays_mod, "GEN_CHUNK", 97)  # many ragged chunks
    chunked = make_rays(scene, kind, 40, 30, order="morton", seed=4, ao_samples=3)
    for f in ("origins", "directions", "tmin", "tmax", "pixel"):
        assert np.ascontiguousarray(getattr(whole, f)).tobytes() == np.ascontiguousarray(getattr(chunked, f)).tobytes()


def test_tile8_order_band_by_band_is_the_tile_order():
    for w, h in ((13, 7), (64, 48), (100, 37), (9, 17)):
        y, x = np.divmod(np.arange(w * h), w)
        key = ((((y >> 3) * -(-w // 8) + (x >> 3)) << 6) | ((y & 7) << 3) | (x & 7))
        np.testing.assert_array_equal(pixel_order(w, h, "tile8"), np.argsort(key, kind="stable"))


def test_slices_of_a_ray_set():
    p = make_rays(load_scene("bumpy"), "primary", 16, 8)
    s = p.slice(64, 100)
    assert s.n == 36 and np.array_equal(s.pixel, p.pixel[64:100]) and s.kind == p.kind
    with pytest.raises(ValueError, match="outside"):
        p.slice(100, 200)
