import csv
import io
import math

import numpy as np
import pytest
import torch

import sdca_geom as g
from sdca_models.app import analytics as A

F64 = torch.float64


def _camera(B=1):
    return g.GroundCamera.from_fov(
        torch.full((B,), 6.0, dtype=F64), torch.full((B,), 0.8, dtype=F64), (384, 512)
    )


def _disc_sum(bev_map: np.ndarray, u: int, v: int, r: float) -> float:
    H, W = bev_map.shape
    total = 0.0
    for dv in range(-math.ceil(r), math.ceil(r) + 1):
        for du in range(-math.ceil(r), math.ceil(r) + 1):
            if du * du + dv * dv <= r * r and 0 <= v + dv < H and 0 <= u + du < W:
                total += bev_map[v + dv, u + du]
    return total


def test_known_layout():
    cam = _camera()
    xc = float(cam.bev_center()[0, 0])
    world = torch.tensor([[xc, 0.0], [xc + 1.0, 0.0], [xc - 3.0, 2.5]], dtype=F64)
    (rep,), maps = A.analyze_world_points([world], cam, (384, 512))
    assert rep.num_people == 3
    assert [(i, j) for i, j, _ in rep.violating_pairs] == [(0, 1)]
    assert rep.violating_pairs[0][2] == pytest.approx(1.0)
    assert [p.neighbours for p in rep.people] == [1, 1, 0]
    assert rep.num_in_violation == 2
    np.testing.assert_allclose([[p.x_m, p.y_m] for p in rep.people], world.numpy())
    # local risk = the map's mass within d0 of each person's pixel (brute force)
    r = 1.5 / rep.metres_per_bev_px
    m = maps[0, 0].numpy()
    for p in rep.people:
        ref = _disc_sum(m, math.floor(p.u_bev + 0.5), math.floor(p.v_bev + 0.5), r)
        assert p.risk == pytest.approx(ref, rel=1e-6)
    assert [round(p.risk) for p in rep.people] == [2, 2, 1]
    assert rep.compliance["risk<2"] == pytest.approx(1 / 3)
    assert rep.compliance["risk<5"] == 1.0
    # image positions are the ground points' projections
    uv, _ = cam.world_to_image(world[None])
    np.testing.assert_allclose([[p.u_img, p.v_img] for p in rep.people], uv[0].numpy(), rtol=1e-9)
    # global risk: mass under the mask / area of the map
    mask = g.risk_mask(g.risk_map(maps, rep.metres_per_bev_px))
    expected = float((maps * mask).sum()) / (384 * 512 * rep.metres_per_bev_px**2)
    assert rep.global_risk_per_m2 == pytest.approx(expected)


def test_people_outside_the_bev_region_are_left_out():
    cam = _camera()
    xc = float(cam.bev_center()[0, 0])
    world = torch.tensor([[xc, 0.0], [xc + 500.0, 0.0]], dtype=F64)
    (rep,), _ = A.analyze_world_points([world], cam, (384, 512))
    assert rep.num_people == 1


def test_bev_map_analysis_recovers_positions():
    cam = _camera(2)
    xc = float(cam.bev_center()[0, 0])
    worlds = [torch.tensor([[xc + 2.0, 1.0], [xc - 2.0, -3.0]], dtype=F64), torch.zeros(0, 2, dtype=F64)]
    _, maps = A.analyze_world_points(worlds, cam, (384, 512))
    reps = A.analyze_bev_maps(maps.float(), cam, names=["a", "b"])
    assert [r.image for r in reps] == ["a", "b"] and reps[1].num_people == 0
    got = sorted((p.x_m, p.y_m) for p in reps[0].people)
    want = sorted(map(tuple, worlds[0].tolist()))
    s = reps[0].metres_per_bev_px
    np.testing.assert_allclose(got, want, atol=0.5 * math.sqrt(2) * s)


def test_summary_csv_and_pictures(tmp_path):
    cam = _camera(2)
    xc = float(cam.bev_center()[0, 0])
    worlds = [
        torch.tensor([[xc, 0.0], [xc + 0.8, 0.0], [xc + 0.4, 0.6]], dtype=F64),
        torch.tensor([[xc, 0.0]], dtype=F64),
    ]
    reps, maps = A.analyze_world_points(worlds, cam, (384, 512), names=["crowded", "alone"])
    summ = A.summarize(reps, top_k=1)
    assert summ.num_people == 4 and summ.num_images == 2
    assert sum(summ.individual_risk_histogram["counts"]) == 4
    assert summ.share_in_violation == pytest.approx(3 / 4)
    assert summ.riskiest_images[0]["image"] == "crowded"
    assert "| images | 2 |" in summ.markdown()
    rows = list(csv.DictReader(io.StringIO(A.people_csv(reps))))
    assert (
        len(rows) == 4
        and rows[0]["image"] == "crowded"
        and float(rows[3]["x_m"]) == pytest.approx(xc, abs=1e-3)
    )
    img = np.zeros((384, 512, 3), dtype=np.uint8)
    p1 = A.save_analysis_picture(img, cam[0], maps[:1], reps[0], tmp_path / "a.png")
    p2 = A.save_risk_histogram(summ, tmp_path / "h.png")
    for p in (p1, p2):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_bad_input():
    with pytest.raises(ValueError, match="camera has batch size 1 but bev_map has 2"):
        A.analyze_bev_maps(torch.zeros(2, 1, 8, 8), _camera(1))
    with pytest.raises(ValueError, match="bev_map must be a"):
        A.analyze_bev_maps(torch.zeros(8, 8), _camera(1))
    with pytest.raises(ValueError, match="one \\(K, 2\\) tensor per camera"):
        A.analyze_world_points([], _camera(1), (8, 8))


def _crowd(n_side: int = 21):
    """``n_side × (n_side + 1)`` people on a 5 cm grid: every two closer than 1.5 m (diagonal 1.45 m)."""
    cam = g.GroundCamera.from_fov(torch.tensor([6.0], dtype=F64), torch.tensor([0.8], dtype=F64), (96, 128))
    xc = float(cam.bev_center()[0, 0])
    xs, ys = np.meshgrid(np.arange(n_side) * 0.05, np.arange(n_side + 1) * 0.05, indexing="ij")
    world = torch.tensor(np.stack([xc + xs.ravel(), ys.ravel() - 0.5], -1), dtype=F64)
    (rep,), maps = A.analyze_world_points([world], cam, (96, 128))
    return cam, rep, maps, world.numpy()


class TestManyPairs:
    """A dense crowd (~100k pairs closer than d0): bounded JSON and pictures, exact totals."""

    @pytest.fixture(scope="class")
    def crowd(self):
        return _crowd()

    def test_all_pairs_are_counted(self, crowd):
        _, rep, _, world = crowd
        n = len(world)
        assert rep.num_people == n == 462
        assert rep.num_violating_pairs == n * (n - 1) // 2 == 106_491

    def test_json_lists_the_closest_pairs_and_the_total(self, crowd):
        _, rep, _, world = crowd
        d = rep.to_dict()
        assert d["num_violating_pairs"] == 106_491 and d["violating_pairs_truncated"] is True
        listed = d["violating_pairs"]
        assert len(listed) == A.MAX_JSON_PAIRS
        assert [(p["i"], p["j"]) for p in listed] == sorted((p["i"], p["j"]) for p in listed)
        # the listed distances are the smallest ones (numpy brute force over all pairs)
        dist = np.linalg.norm(world[:, None] - world[None], axis=-1)[np.triu_indices(len(world), 1)]
        np.testing.assert_allclose(
            sorted(p["distance_m"] for p in listed), np.sort(dist)[: A.MAX_JSON_PAIRS], atol=1e-9
        )
        for p in listed[:50]:
            assert p["distance_m"] == pytest.approx(np.linalg.norm(world[p["i"]] - world[p["j"]]))
        # every pair is in the CSV
        rows = A.pairs_csv([rep]).splitlines()
        assert rows[0] == "image,i,j,distance_m,distance_sd_m,p_closer" and len(rows) == 1 + 106_491

    def test_small_reports_list_every_pair(self):
        cam = _camera()
        xc = float(cam.bev_center()[0, 0])
        world = torch.tensor([[xc, 0.0], [xc + 1.0, 0.0], [xc + 0.5, 0.2]], dtype=F64)
        (rep,), _ = A.analyze_world_points([world], cam, (384, 512))
        d = rep.to_dict()
        assert d["num_violating_pairs"] == 3 and d["violating_pairs_truncated"] is False
        assert [(p["i"], p["j"]) for p in d["violating_pairs"]] == [(0, 1), (0, 2), (1, 2)]

    def test_picture_draws_a_bounded_collection(self, crowd, tmp_path, monkeypatch):
        from matplotlib.collections import LineCollection

        cam, rep, maps, _ = crowd
        figs = []
        save = A._save

        def keep(fig, path):
            figs.append(fig)
            return save(fig, path)

        monkeypatch.setattr(A, "_save", keep)
        img = np.zeros((96, 128, 3), dtype=np.uint8)
        path = A.save_analysis_picture(img, cam, maps, rep, tmp_path / "crowd.png")
        assert path.read_bytes()[:4] == b"\x89PNG"
        (fig,) = figs
        image_ax, bev_ax = fig.axes[:2]  # then the colour bar
        for ax in (image_ax, bev_ax):
            cols = [c for c in ax.collections if isinstance(c, LineCollection)]
            assert sum(len(c.get_segments()) for c in cols) == A.MAX_DRAWN_PAIRS
            assert len(ax.lines) <= 2  # the view outline and the scale bar, not one line per pair
            assert len(ax.texts) <= 1  # no per-pair distance labels
        # The drawn artists, not a clock, guard against the old hang (one ax.plot per pair).
        assert "showing 2,000 of 106,491 pairs" in image_ax.get_title()
