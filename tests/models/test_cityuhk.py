"""Tests of the CityUHK-X-BEV Dataset, flips, batches, splits, the CSV parser and the builder."""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import sdca_geom as g
from sdca_models.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    CityUHKBEV,
    SceneFormatError,
    build_from_original,
    camera_from_batch,
    collate_sdca,
    hflip_item,
    make_splits,
    parse_annotation_csv,
    read_splits,
    write_splits,
)
from sdca_models.data import synthetic as S
from sdca_models.data.cityuhk.build import _resample_matrix
from sdca_models.data.h5io import write_scene
from tests.geom.reference import backproject_to_plane, project

REAL_CSV = Path("/work/shared/data/cityuhk-x-bev-annotations")
CFG = S.SynthConfig.preset("small", num_scenes=3, images_per_scene=2, seed=11)
CONTRACT = {
    "image": ((3, 96, 128), torch.float32),
    "head_map": ((1, 96, 128), torch.float32),
    "feet_map": ((1, 96, 128), torch.float32),
    "bev_map": ((1, 96, 128), torch.float32),
    "roi_mask": ((1, 96, 128), torch.float32),
    "camera_height": ((), torch.float32),
    "camera_angle": ((), torch.float32),
    "camera_fu": ((), torch.float32),
    "camera_fv": ((), torch.float32),
    "bev_scale": ((), torch.float32),
    "num_people": ((), torch.int64),
    "index": ((), torch.int64),
}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    S.generate_dataset(out, CFG, workers=1, progress=False)
    return out


# ------------------------------------------------------------------------------------------------
# Dataset items and batches.
# ------------------------------------------------------------------------------------------------


class TestDataset:
    def test_item_follows_the_contract(self, root):
        ds = CityUHKBEV(root)
        assert len(ds) == CFG.num_scenes * CFG.images_per_scene
        it = ds[3]
        for k, (shape, dtype) in CONTRACT.items():
            assert tuple(it[k].shape) == shape and it[k].dtype == dtype, k
        n = int(it["num_people"])
        for k in ("head_points", "feet_points", "world_points", "bev_points"):
            assert tuple(it[k].shape) == (n, 2) and it[k].dtype == torch.float32
        assert it["feet_visible"].dtype == torch.bool and tuple(it["feet_visible"].shape) == (n,)
        assert int(it["index"]) == 3
        assert set(torch.unique(it["roi_mask"]).tolist()) <= {0.0, 1.0}

    def test_values_match_the_file(self, root):
        ds = CityUHKBEV(root, normalize=False)
        raw = CityUHKBEV(root)
        stem, i = ds.entries[4]
        with h5py.File(root / f"{stem}.h5", "r") as f:
            n = int(f["num_annotations"][i])
            img = f["image"][i].astype(np.float32)
            np.testing.assert_allclose(ds[4]["image"].numpy(), img / 255.0, rtol=1e-6)
            mean = np.array(IMAGENET_MEAN, dtype=np.float32)[:, None, None]
            std = np.array(IMAGENET_STD, dtype=np.float32)[:, None, None]
            np.testing.assert_allclose(raw[4]["image"].numpy(), (img / 255.0 - mean) / std, atol=1e-5)
            np.testing.assert_array_equal(ds[4]["feet_points"].numpy(), f["feet_annotation"][i, :2, :n].T)
            np.testing.assert_array_equal(ds[4]["feet_visible"].numpy(), f["feet_visible"][i, :n] == 1)
            assert float(ds[4]["camera_angle"]) == pytest.approx(float(f["camera_angle"][i]))

    def test_collate_pads_and_camera(self, root):
        ds = CityUHKBEV(root)
        items = [ds[i] for i in range(4)]
        batch = collate_sdca(items)
        K = max(int(it["num_people"]) for it in items)
        assert tuple(batch["feet_points"].shape) == (4, K, 2)
        assert tuple(batch["image"].shape) == (4, 3, 96, 128)
        for b, it in enumerate(items):
            n = int(it["num_people"])
            torch.testing.assert_close(batch["world_points"][b, :n], it["world_points"])
            assert (batch["world_points"][b, n:] == 0).all() and not batch["feet_visible"][b, n:].any()
        cam = camera_from_batch(batch, dtype=torch.float64)
        assert cam.batch_size == 4 and camera_from_batch(batch).dtype == torch.float32
        torch.testing.assert_close(cam.uc, torch.full((4,), 64.0, dtype=torch.float64))
        torch.testing.assert_close(cam.vc, torch.full((4,), 48.0, dtype=torch.float64))
        # The cameras reproduce the stored BEV coordinates from the feet annotations.
        bev, _ = cam.image_to_bev(batch["feet_points"].double(), (96, 128))
        for b, it in enumerate(items):
            n = int(it["num_people"])
            torch.testing.assert_close(bev[b, :n].float(), it["bev_points"], atol=2e-3, rtol=1e-4)

    def test_collate_errors(self, root):
        ds = CityUHKBEV(root)
        a, b = ds[0], dict(ds[1])
        b["image"] = b["image"][:, :-1]
        with pytest.raises(ValueError, match="'image'"):
            collate_sdca([a, b])
        del b["image"]
        with pytest.raises(ValueError, match="keys"):
            collate_sdca([a, b])

    def test_splits(self, root):
        splits = read_splits(root / "splits.json")
        every = {(f"scene_{s:03d}", i) for s in range(CFG.num_scenes) for i in range(CFG.images_per_scene)}
        for prot in ("mixed", "scene"):
            parts = [set(splits[prot][p]) for p in ("train", "val", "test")]
            assert set().union(*parts) == every
            assert sum(len(p) for p in parts) == len(every)
        scenes = [{s for s, _ in splits["scene"][p]} for p in ("train", "val", "test")]
        assert not (scenes[0] & scenes[1]) and not (scenes[0] & scenes[2]) and not (scenes[1] & scenes[2])
        ds = CityUHKBEV(root, split="test", protocol="scene")
        assert {s for s, _ in ds.entries} == scenes[2]

    def test_split_ratios(self):
        counts = {f"scene_{i:03d}": 50 for i in range(20)}
        sp = make_splits(counts, seed=1)
        n = {p: len(sp["mixed"][p]) for p in ("train", "val", "test")}
        assert n["test"] == 200 and n["val"] == 160 and n["train"] == 640  # train : val = 4 : 1
        ns = {p: len({s for s, _ in sp["scene"][p]}) for p in ("train", "val", "test")}
        assert ns == {"train": 13, "val": 3, "test": 4}
        assert make_splits(counts, seed=1) == sp and make_splits(counts, seed=2) != sp

    def test_bad_split_and_root(self, root, tmp_path):
        with pytest.raises(SceneFormatError, match="no part 'holdout'"):
            CityUHKBEV(root, split="holdout")
        write_splits(tmp_path / "s.json", {"mixed": {"train": [["scene_000", 99]]}})
        with pytest.raises(SceneFormatError, match=r"s\.json.*scene_000.*99"):
            CityUHKBEV(root, split="train", split_file=tmp_path / "s.json")
        (tmp_path / "bad.json").write_text("{")
        with pytest.raises(SceneFormatError, match=r"bad\.json"):
            CityUHKBEV(root, split="train", split_file=tmp_path / "bad.json")
        with pytest.raises(FileNotFoundError, match="no scene"):
            CityUHKBEV(tmp_path)
        with pytest.raises(ValueError, match="hflip"):
            CityUHKBEV(root, hflip=2.0)

    def test_broken_scene_files(self, root, tmp_path):
        src = (root / "scene_000.h5").read_bytes()
        (tmp_path / "scene_000.h5").write_bytes(src[: len(src) // 2])
        with pytest.raises(SceneFormatError, match=r"scene_000\.h5.*HDF5"):
            CityUHKBEV(tmp_path)
        with h5py.File(root / "scene_001.h5", "r") as f, h5py.File(tmp_path / "scene_000.h5", "w") as o:
            for k in f:
                if k != "bev_coord":
                    o.create_dataset(k, data=f[k][()])
        with pytest.raises(SceneFormatError, match=r"scene_000\.h5.*bev_coord"):
            CityUHKBEV(tmp_path)
        with h5py.File(root / "scene_001.h5", "r") as f, h5py.File(tmp_path / "scene_000.h5", "w") as o:
            for k in f:
                o.create_dataset(k, data=f[k][()] if k != "head_map" else f[k][:, :, :5])
        with pytest.raises(SceneFormatError, match=r"'head_map'.*H"):
            CityUHKBEV(tmp_path)

    def test_file_without_extra_keys(self, root, tmp_path):
        """Real files lack feet_visible/head_height and may store roi_mask as (N, H_B, W_B) bool."""
        with h5py.File(root / "scene_001.h5", "r") as f, h5py.File(tmp_path / "scene_000.h5", "w") as o:
            for k in f:
                if k in ("feet_visible", "head_height"):
                    continue
                data = f[k][()]
                o.create_dataset(k, data=data[:, 0].astype(bool) if k == "roi_mask" else data)
        it = CityUHKBEV(tmp_path)[0]
        assert it["feet_visible"].all() and tuple(it["roi_mask"].shape) == (1, 96, 128)

    def test_dataloader_workers(self, root):
        ds = CityUHKBEV(root, hflip=0.5)
        loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate_sdca)
        batches = list(loader)
        assert sum(len(b["index"]) for b in batches) == len(ds)


# ------------------------------------------------------------------------------------------------
# Untrusted files: values, damaged objects, split files.
# ------------------------------------------------------------------------------------------------


def _copy(root, dst):
    import shutil

    for p in root.iterdir():
        shutil.copy(p, dst / p.name)
    return dst


def _one_line(exc_info) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg
    return msg


class TestUntrustedFiles:
    @pytest.mark.parametrize("key", ["head_map", "feet_map", "bev_map"])
    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -0.5])
    def test_bad_map_values_name_file_key_and_image(self, root, tmp_path, key, bad):
        """A NaN/inf/negative map used to load and fail later (as a loss, blamed on "pred")."""
        d = _copy(root, tmp_path)
        with h5py.File(d / "scene_001.h5", "r+") as f:
            f[key][1, 0, 10, 20] = bad
        ds = CityUHKBEV(d, normalize=False)  # opening stays cheap: maps are checked per item
        ds[0]  # scene_000 is fine
        n0 = ds.info["scene_000"].n_images
        ds[n0]  # scene_001 image 0 is fine
        with pytest.raises(SceneFormatError) as e:
            ds[n0 + 1]
        msg = _one_line(e)
        assert msg.startswith(str(d / "scene_001.h5")) and f"key '{key}', image 1" in msg

    @pytest.mark.parametrize(
        "key, index", [("world_coord", (0, 0, 0)), ("head_annotation", (1, 1, 0)), ("bev_center", (0, 1))]
    )
    def test_non_finite_coordinates_are_refused_on_open(self, root, tmp_path, key, index):
        d = _copy(root, tmp_path)
        with h5py.File(d / "scene_002.h5", "r+") as f:
            f[key][index] = np.nan
        with pytest.raises(SceneFormatError, match=rf"scene_002\.h5: key '{key}' must be finite") as e:
            CityUHKBEV(d)
        _one_line(e)

    @pytest.mark.parametrize("key", ["camera_fu", "image", "world_coord"])
    def test_damaged_object_header_names_file_and_key(self, root, tmp_path, key):
        """Bytes over a dataset's object header used to raise h5py's raw KeyError."""
        d = _copy(root, tmp_path)
        path = d / "scene_000.h5"
        with h5py.File(path, "r") as f:
            addr = h5py.h5o.get_info(f[key].id).addr
        data = bytearray(path.read_bytes())
        data[addr : addr + 4] = b"\xff\xff\xff\xff"
        path.write_bytes(bytes(data))
        with pytest.raises(SceneFormatError) as e:
            CityUHKBEV(d)
        msg = _one_line(e)
        assert msg.startswith(f"{path}: key '{key}' cannot be opened")

    def _splits_with(self, root, tmp_path, entry, part="val", protocol="mixed"):
        import json

        d = _copy(root, tmp_path)
        data = json.loads((d / "splits.json").read_text())
        data["protocols"][protocol][part].append(entry)
        (d / "splits.json").write_text(json.dumps(data))
        return d

    @pytest.mark.parametrize(
        "entry, what",
        [
            (["scene_000", 1.5], "index must be an integer"),
            (["scene_000", True], "index must be an integer"),
            (["scene_000", -1], "index must be an integer"),
            (["../outside/scene_000", 0], "file name in the data folder"),
            (["/tmp/scene_000", 0], "file name in the data folder"),
            ([".scene_000", 0], "file name in the data folder"),
            ([7, 0], "file name in the data folder"),
            (["scene_000"], "pairs"),
        ],
    )
    def test_bad_split_entries(self, root, tmp_path, entry, what):
        (tmp_path / "d").mkdir()
        d = self._splits_with(root, tmp_path / "d", entry)
        with pytest.raises(SceneFormatError, match=what) as e:
            CityUHKBEV(d, split="train")
        msg = _one_line(e)
        assert msg.startswith(f"{d / 'splits.json'}: protocol 'mixed', part 'val'")

    def test_a_split_cannot_reach_outside_the_data_folder(self, root, tmp_path):
        """``../outside/scene_000`` used to open a scene file of another folder."""
        (tmp_path / "d").mkdir()
        (tmp_path / "outside").mkdir()
        _copy(root, tmp_path / "outside")
        d = self._splits_with(root, tmp_path / "d", ["../outside/scene_000", 0], part="train")
        with pytest.raises(SceneFormatError, match="file name in the data folder"):
            CityUHKBEV(d, split="train")

    def test_duplicates_in_a_part_and_across_parts(self, root, tmp_path):
        import json

        (tmp_path / "a").mkdir()
        train = json.loads((root / "splits.json").read_text())["protocols"]["mixed"]["train"]
        d = self._splits_with(root, tmp_path / "a", train[0], part="train")
        with pytest.raises(SceneFormatError, match="twice in this part"):
            CityUHKBEV(d, split="train")
        (tmp_path / "b").mkdir()
        d = self._splits_with(root, tmp_path / "b", train[0], part="test")
        with pytest.raises(SceneFormatError, match="also in part 'train'"):
            CityUHKBEV(d, split="val")

    def test_other_format_is_refused(self, tmp_path):
        (tmp_path / "splits.json").write_text('{"format": "other-2", "protocols": {}}')
        with pytest.raises(SceneFormatError, match="format"):
            read_splits(tmp_path / "splits.json")


# ------------------------------------------------------------------------------------------------
# Horizontal flip.
# ------------------------------------------------------------------------------------------------


class TestFlip:
    def test_geometry_is_consistent(self, root):
        """Flipped annotations map through the same camera to mirrored world points (y -> -y)."""
        ds = CityUHKBEV(root, normalize=False)
        for idx in (0, 3):
            it = ds[idx]
            fl = hflip_item(it)
            n = int(it["num_people"])
            h, th = float(it["camera_height"]), float(it["camera_angle"])
            fu, fv = float(it["camera_fu"]), float(it["camera_fv"])
            intr = (fu, fv, 64.0, 48.0)
            world = fl["world_points"].double().numpy()
            np.testing.assert_allclose(world[:, 1], -it["world_points"][:, 1].double().numpy())
            xy, _ = backproject_to_plane(fl["feet_points"].double().numpy(), h, th, *intr, plane_height=0.0)
            np.testing.assert_allclose(xy, world, atol=3e-3 * max(1.0, np.abs(world).max()))
            uv, _ = project(np.column_stack([world, np.zeros(n)]), h, th, *intr)
            np.testing.assert_allclose(uv, fl["feet_points"].numpy(), atol=2e-3)
            cam = camera_from_batch(fl, dtype=torch.float64)
            bev = cam.world_to_bev(fl["world_points"][None].double(), (96, 128))[0]
            torch.testing.assert_close(bev.float(), fl["bev_points"], atol=2e-3, rtol=1e-4)

    def test_arrays_mirror_about_half_width(self, root):
        it = CityUHKBEV(root, normalize=False)[2]
        fl = hflip_item(it)
        W = it["image"].shape[-1]
        for k in ("image", "head_map", "bev_map", "roi_mask"):
            torch.testing.assert_close(fl[k][..., 1:], it[k][..., 1:].flip(-1))
            for u in (1, 5, W - 1):
                torch.testing.assert_close(fl[k][..., u], it[k][..., W - u])
        assert (fl["head_map"][..., 0] == 0).all()
        torch.testing.assert_close(fl["image"][..., 0], fl["image"][..., 1])

    def test_flipped_maps_equal_rerendered_maps(self, root):
        """Away from the left/right borders the mirrored map is the map rendered at the mirrored points."""
        it = CityUHKBEV(root, normalize=False)[1]
        fl = hflip_item(it)
        n = int(it["num_people"])
        W = it["image"].shape[-1]
        u = it["feet_points"][:, 0]
        inner = (u > 16) & (u < W - 17)
        ref = g.render_heatmap(fl["feet_points"][None].double(), (96, 128), 5.0, valid=inner[None])[0]
        own = g.render_heatmap(it["feet_points"][None].double(), (96, 128), 5.0, valid=inner[None])[0]
        assert n > 0 and int(inner.sum()) > 0
        # Only the interior people: compare against the mirrored map of the same interior people.
        mirrored = hflip_item({**it, "head_map": own.float(), "feet_map": own.float()})["feet_map"]
        torch.testing.assert_close(mirrored.double(), ref, atol=1e-6, rtol=1e-5)

    def test_twice_is_identity_except_column_zero(self, root):
        it = CityUHKBEV(root, normalize=False)[5]
        back = hflip_item(hflip_item(it))
        for k, v in it.items():
            if v.dim() >= 3:
                torch.testing.assert_close(back[k][..., 1:], v[..., 1:])
            else:
                torch.testing.assert_close(back[k], v, atol=1e-5, rtol=1e-6)

    def test_dataset_flip_probability(self, root):
        torch.manual_seed(0)
        always = CityUHKBEV(root, normalize=False, hflip=1.0)[0]
        plain = CityUHKBEV(root, normalize=False)[0]
        torch.testing.assert_close(always["feet_points"], hflip_item(plain)["feet_points"])


# ------------------------------------------------------------------------------------------------
# CSV parser.
# ------------------------------------------------------------------------------------------------


@pytest.mark.skipif(not REAL_CSV.is_dir(), reason="real CityUHK-X-BEV annotation CSVs not present")
@pytest.mark.parametrize(
    "name,people,estimated",
    [("scene_001.csv", 580, 144), ("scene_020.csv", 1055, 143), ("scene_040.csv", 1362, 230)],
)
def test_real_csvs(name, people, estimated):
    images = parse_annotation_csv(REAL_CSV / name)
    assert len(images) == 60
    assert sum(a.n for a in images) == people
    assert sum(int((~a.visible).sum()) for a in images) == estimated
    for a in images:
        assert a.source.endswith(".jpg") and a.n >= 1
        # Heads are inside the 1536 x 2048 image; estimated feet may lie below its bottom.
        assert (a.head >= 0).all() and (a.head[:, 0] < 1536).all() and (a.head[:, 1] < 2048).all()
        assert (a.feet >= 0).all() and (a.feet[:, 1] < 2048).all()
        assert (a.visible[a.feet[:, 0] >= 1536]).sum() <= 1
        # The feet lie below the heads (larger row) for upright people.
        assert np.mean(a.feet[:, 0] > a.head[:, 0]) > 0.95


def _write_csv(path: Path, rows: list[tuple[str, str, str, str]]) -> Path:
    lines = ["url,source,head,feet,type"]
    lines += [f'http://x/{i}.png,{src},"{h}","{f}",{t}' for i, (src, h, f, t) in enumerate(rows)]
    path.write_text("\n".join(lines) + "\n")
    return path


class TestCSVParser:
    def test_parses_tuples_and_types(self, tmp_path):
        p = _write_csv(
            tmp_path / "a.csv",
            [
                ("a.jpg", "(10, 20)", "(30.5, 21.0)", "Valid"),
                ("a.jpg", "( 11 ,22 )", "(1e2, 2.)", "Estimation"),
                ("b.jpg", "(0, 0)", "(5.0, 6.0)", "Valid"),
            ],
        )
        imgs = parse_annotation_csv(p)
        assert [a.source for a in imgs] == ["a.jpg", "b.jpg"]
        np.testing.assert_array_equal(imgs[0].head, [[10, 20], [11, 22]])
        np.testing.assert_array_equal(imgs[0].feet, [[30.5, 21.0], [100.0, 2.0]])
        assert imgs[0].visible.tolist() == [True, False]
        assert imgs[0].lines.tolist() == [2, 3] and imgs[1].lines.tolist() == [4]

    @pytest.mark.parametrize(
        "bad", ["(10, )", "10, 20", "(10; 20)", "(1, 2, 3)", "(nan, 2)", "(__import__, 1)", "(1, 2) x"]
    )
    def test_malformed_tuple_names_line(self, tmp_path, bad):
        p = _write_csv(
            tmp_path / "a.csv", [("a.jpg", "(1, 2)", "(3, 4)", "Valid"), ("a.jpg", "(1, 2)", bad, "Valid")]
        )
        with pytest.raises(SceneFormatError, match=r"a\.csv, line 3: column 'feet'"):
            parse_annotation_csv(p)

    def test_other_errors(self, tmp_path):
        p = _write_csv(tmp_path / "a.csv", [("a.jpg", "(1, 2)", "(3, 4)", "Visible")])
        with pytest.raises(SceneFormatError, match="line 2: column 'type'"):
            parse_annotation_csv(p)
        (tmp_path / "b.csv").write_text('url,source,head,type\nx,a.jpg,"(1, 2)",Valid\n')
        with pytest.raises(SceneFormatError, match=r"b\.csv, line 1: missing column.*feet"):
            parse_annotation_csv(tmp_path / "b.csv")
        (tmp_path / "c.csv").write_text('url,source,head,feet,type\nx,a.jpg,"(1, 2)"\n')
        with pytest.raises(SceneFormatError, match=r"c\.csv, line 2"):
            parse_annotation_csv(tmp_path / "c.csv")
        with pytest.raises(SceneFormatError, match="cannot open"):
            parse_annotation_csv(tmp_path / "missing.csv")


# ------------------------------------------------------------------------------------------------
# Builder from the original format.
# ------------------------------------------------------------------------------------------------


def test_resample_matrix_keeps_scaled_centres():
    R = _resample_matrix(32, 128)
    ramp = np.arange(128, dtype=np.float64)
    out = R @ ramp
    np.testing.assert_allclose(out[1:-1], 4.0 * np.arange(32)[1:-1], atol=1e-5)  # centre of pixel i: 4 i
    np.testing.assert_allclose(R.sum(1), 1.0, rtol=1e-6)


def _original(tmp_path: Path, with_source: bool = True):
    """A tiny original-format scene (192 x 256 images) and its CSV, from known world people."""
    H0, W0 = 192, 256
    rng = np.random.default_rng(5)
    heights, tilts = np.array([6.0, 9.5]), np.array([-30.0, -42.0])
    names = ["20160101_000000_Original.jpg", "20160101_000007_Original.jpg"]
    image = np.zeros((2, H0, W0, 3), dtype=np.uint8)
    image[..., 0] = np.arange(W0) % 256  # a ramp: checks the resampling keeps pixel centres scaled
    rows, truth = [], []
    for i in range(2):
        h, th = heights[i], math.radians(-tilts[i])
        fu, fv = g.focal_from_fov(W0, 57.7), g.focal_from_fov(H0, 44.6)
        n = 5 + 3 * i
        xc = h / math.tan(th)
        world = np.column_stack([rng.uniform(0.6 * xc, 1.4 * xc, n), rng.uniform(-0.3 * xc, 0.3 * xc, n)])
        hh = rng.uniform(1.5, 1.8, n)
        feet, _ = project(np.column_stack([world, np.zeros(n)]), h, th, fu, fv, W0 / 2, H0 / 2)
        head, _ = project(np.column_stack([world, hh]), h, th, fu, fv, W0 / 2, H0 / 2)
        vis = rng.uniform(size=n) < 0.7
        for j in range(n):
            rows.append(
                (
                    names[i],
                    f"({head[j, 1]:.6f}, {head[j, 0]:.6f})",
                    f"({feet[j, 1]:.6f}, {feet[j, 0]:.6f})",
                    "Valid" if vis[j] else "Estimation",
                )
            )
        truth.append({"world": world, "feet": feet, "head": head, "visible": vis})
    orig = tmp_path / "orig.h5"
    with h5py.File(orig, "w") as f:
        f["image"] = image
        f["camera_height"] = heights
        f["camera_angle"] = tilts
        if with_source:
            f["source"] = np.array([s.encode() for s in names])
    # Rows of the second image first: matching uses the names, not the order.
    csv = (
        _write_csv(tmp_path / "orig.csv", rows[5:] + rows[:5])
        if with_source
        else _write_csv(tmp_path / "orig.csv", rows)
    )
    return orig, csv, truth, (H0, W0)


class TestBuilder:
    def test_roundtrip(self, tmp_path):
        orig, csv, truth, (_, W0) = _original(tmp_path)
        size = (48, 64)
        out = build_from_original(orig, csv, tmp_path / "scene_000.h5", image_size=size)
        ds = CityUHKBEV(tmp_path, normalize=False)
        assert len(ds) == 2
        for i, t in enumerate(truth):
            it = ds[i]
            n = len(t["world"])
            assert int(it["num_people"]) == n
            np.testing.assert_allclose(it["feet_points"].numpy(), t["feet"] * (64 / W0), atol=1e-4)
            np.testing.assert_allclose(it["head_points"].numpy(), t["head"] * (64 / W0), atol=1e-4)
            np.testing.assert_allclose(it["world_points"].numpy(), t["world"], rtol=1e-5, atol=1e-4)
            assert it["feet_visible"].tolist() == t["visible"].tolist()
            assert float(it["camera_angle"]) == pytest.approx(math.radians([30.0, 42.0][i]), rel=1e-6)
            assert float(it["camera_fu"]) == pytest.approx(g.focal_from_fov(64, 57.7), rel=1e-6)
            assert float(it["feet_map"].sum()) == pytest.approx(n, abs=1e-3)
            assert float(it["roi_mask"].sum()) > 0
            # Ramp: stored column u holds the original column 4 u.
            np.testing.assert_allclose(it["image"][0, 10, 1:-1].numpy() * 255, 4 * np.arange(1, 63), atol=0.6)
        with h5py.File(out, "r") as f:
            assert f["head_annotation"].shape == (2, 3, 8) and f["image"].dtype == np.uint8

    def test_order_matching_without_names(self, tmp_path):
        orig, csv, truth, _ = _original(tmp_path, with_source=False)
        build_from_original(orig, csv, tmp_path / "scene_000.h5", image_size=(48, 64))
        ds = CityUHKBEV(tmp_path)
        assert [int(ds[i]["num_people"]) for i in range(2)] == [5, 8]
        for i, t in enumerate(truth):
            np.testing.assert_allclose(ds[i]["world_points"].numpy(), t["world"], rtol=1e-5, atol=1e-4)

    def test_errors(self, tmp_path):
        orig, csv, _, _ = _original(tmp_path)
        with h5py.File(orig, "a") as f:
            f["camera_angle"][...] = np.array([30.0, 42.0])  # positive: not the original's convention
        with pytest.raises(SceneFormatError, match=r"orig\.h5.*'camera_angle'\[0\].*negative"):
            build_from_original(orig, csv, tmp_path / "scene_000.h5", image_size=(48, 64))
        with h5py.File(orig, "a") as f:
            del f["camera_height"]
        with pytest.raises(SceneFormatError, match="missing key 'camera_height'"):
            build_from_original(orig, csv, tmp_path / "scene_000.h5", image_size=(48, 64))
        orig, csv, _, _ = _original(tmp_path)
        _write_csv(csv, [("other.jpg", "(1, 2)", "(150, 4)", "Valid")])
        with pytest.raises(SceneFormatError, match=r"orig\.csv, line 2: source 'other\.jpg'"):
            build_from_original(orig, csv, tmp_path / "scene_000.h5", image_size=(48, 64))
        assert not (tmp_path / "scene_000.h5").exists()


def test_write_scene_roundtrip_through_dataset(tmp_path):
    arrays = S.generate_scene(CFG, 0)
    write_scene(tmp_path / "scene_007.h5", arrays, compression="lzf")
    ds = CityUHKBEV(tmp_path, normalize=False)
    it = ds[1]
    n = int(arrays["num_annotations"][1])
    np.testing.assert_array_equal(it["bev_points"].numpy(), arrays["bev_coord"][1, :2, :n].T)
    np.testing.assert_array_equal(it["bev_map"].numpy(), arrays["bev_map"][1])
