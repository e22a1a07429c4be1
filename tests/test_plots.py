"""Per-pixel pictures: per-ray and per-wave values mapped to pixels, a shared colour scale, the command."""

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")

from simt_raycast import plots  # noqa: E402
from simt_raycast.cli import main  # noqa: E402
from simt_raycast.experiment import compare  # noqa: E402
from simt_raycast.rays import make_rays  # noqa: E402
from simt_raycast.catalogue import load_scene  # noqa: E402

W, H = 32, 24


@pytest.fixture(scope="module")
def b1():
    sc = load_scene("bumpy")
    cmp = compare(sc, variants=["stack-lds", "stack-global"], kinds=("bounce1",), resolution=(W, H))
    rays = make_rays(sc, "bounce1", W, H, order="tile8")
    return cmp, rays


def test_per_wave_statistics_add_up(b1):
    cmp, _ = b1
    for r in cmp.runs:
        pw = r.sim.per_wave
        n_waves = -(-r.sim.n_lanes // r.sim.gpu.wave_size)
        assert set(pw) >= {"instructions", "active_lanes", "l1_requests", "l1_misses", "cycles"}
        assert all(len(v) == n_waves for v in pw.values())
        assert pw["instructions"].sum() == r.sim.wave_instructions
        assert pw["active_lanes"].sum() == r.sim.active_lanes
        assert pw["l1_requests"].sum() == r.sim.memory.l1.accesses
        assert pw["l1_misses"].sum() == r.sim.memory.l1.misses


def test_pixel_image_maps_rays_to_their_pixels(b1):
    cmp, rays = b1
    run = cmp.runs[0]
    assert len(rays) < W * H  # secondary rays: fewer rays than pixels
    img = plots.pixel_image(plots.per_ray(run, "nodes"), rays)
    assert img.shape == (H, W)
    assert np.isnan(img).sum() == W * H - len(np.unique(rays.pixel))
    y, x = divmod(int(rays.pixel[5]), W)
    assert img[y, x] == run.traversal.nodes[5]
    assert np.nansum(img) == run.traversal.nodes.sum()  # one bounce ray a pixel


def test_per_wave_metrics_are_shared_by_the_wave(b1):
    cmp, _ = b1
    run = cmp.runs[0]
    eff = plots.per_ray(run, "simd_efficiency")
    ws = run.sim.gpu.wave_size
    pw = run.sim.per_wave
    assert eff[0] == pytest.approx(pw["active_lanes"][0] / (ws * pw["instructions"][0]))
    assert np.all((eff > 0) & (eff <= 1))
    miss = plots.per_ray(run, "l1_misses")
    assert miss.sum() == pytest.approx(pw["l1_misses"].sum())
    with pytest.raises(ValueError, match="unknown per-pixel metric"):
        plots.per_ray(run, "bananas")


def test_two_variants_share_one_colour_scale(b1):
    cmp, rays = b1
    fig = plots.pixel_picture(cmp.runs, rays, "l1_misses")
    images = [ax.images[0] for ax in fig.axes if ax.images]
    assert len(images) == 2
    assert images[0].get_clim() == images[1].get_clim()
    top = max(np.nanmax(plots.pixel_image(plots.per_ray(r, "l1_misses"), rays)) for r in cmp.runs)
    assert images[0].get_clim()[1] == pytest.approx(top)
    assert [ax.get_title() for ax in fig.axes if ax.images] == ["stack-lds, bounce1", "stack-global, bounce1"]


def test_picture_command_writes_a_png(tmp_path, capsys):
    out = tmp_path / "b1.png"
    assert main(["picture", "--scene", "bumpy", "--variant", "stack-lds,stack-scratch", "--rays", "bounce1",
                 "--metric", "tris", "--resolution", "24x16", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["picture", "--variant", "a,b,c", "--out", str(out)]) == 2
    assert "one variant or two" in capsys.readouterr().err
