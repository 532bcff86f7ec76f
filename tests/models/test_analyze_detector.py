"""``sdca analyze --detector hog --hog-upscale``: the factor's rule and its refusals."""

from __future__ import annotations

import pytest

from sdca_models.app.cli import UsageError, main
from sdca_models.app.commands.analyze import hog_upscale


@pytest.mark.parametrize(("rows", "expected"), [(384, 3.0), (576, 2.0), (768, 1.5), (1152, 1.0), (1536, 1.0)])
def test_auto_enlarges_small_images_to_about_1152_rows_at_most_3x(rows, expected):
    assert hog_upscale("auto", rows) == pytest.approx(expected)


def test_explicit_factor_is_kept():
    assert hog_upscale("2.5", 384) == 2.5


@pytest.mark.parametrize("bad", ["0", "0.5", "9", "nan", "big"])
def test_bad_factor_is_one_line_exit_2(bad, tmp_path, capsys):
    with pytest.raises(UsageError, match="--hog-upscale"):
        hog_upscale(bad, 384)
    img = tmp_path / "x.png"
    img.write_bytes(b"not read: the factor is refused first")
    code = main(
        ["analyze", str(img), "--detector", "hog", "--hog-upscale", bad, "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--hog-upscale" in err[0]
    assert not (tmp_path / "o").exists()
