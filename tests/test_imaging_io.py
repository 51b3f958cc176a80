"""Image I/O: 8/16-bit round trips, stacks, colour/NaN/missing-file errors."""

import numpy as np
import pytest
import tifffile

from femflow.imaging.io import read_image, read_stack, write_image


@pytest.fixture
def image():
    return np.random.default_rng(0).random((21, 30))


@pytest.mark.parametrize("suffix,bits", [(".tif", 8), (".tif", 16), (".png", 8), (".png", 16),
                                         (".bmp", 8), (".pgm", 8), (".pgm", 16)])
def test_round_trip(tmp_path, image, suffix, bits):
    path = tmp_path / f"im{suffix}"
    write_image(path, image, bits=bits)
    back = read_image(path)
    assert back.dtype == np.float64 and back.shape == image.shape
    q = 2**bits - 1
    assert np.abs(back - image).max() <= 0.5 / q + 1e-12
    np.testing.assert_array_equal(back, np.rint(image * q) / q)


def test_extremes_and_12_bit_scaling(tmp_path):
    a = np.array([[0, 255], [128, 1]], np.uint8)
    tifffile.imwrite(tmp_path / "a.tif", a)
    np.testing.assert_allclose(read_image(tmp_path / "a.tif"), a / 255.0)
    b = np.array([[0, 4095], [65535, 1]], np.uint16)  # 12-bit data in a 16-bit file
    tifffile.imwrite(tmp_path / "b.tif", b)
    np.testing.assert_allclose(read_image(tmp_path / "b.tif"), b / 65535.0)


def test_multipage_tiff(tmp_path, image):
    stack = np.stack([image, image / 2, image / 3])
    write_image(tmp_path / "s.tif", stack, bits=16)
    s = read_stack(tmp_path / "s.tif")
    assert s.shape == (3, 21, 30)
    np.testing.assert_allclose(s, stack, atol=0.5 / 65535 + 1e-12)
    np.testing.assert_allclose(read_image(tmp_path / "s.tif", page=2), stack[2],
                               atol=0.5 / 65535 + 1e-12)
    with pytest.raises(IndexError, match="3 page"):
        read_image(tmp_path / "s.tif", page=3)
    assert read_stack(tmp_path / "s.tif").shape[0] == 3
    write_image(tmp_path / "one.png", image)
    assert read_stack(tmp_path / "one.png").shape == (1, 21, 30)


def test_float_images_pass_through_or_are_refused(tmp_path, image):
    tifffile.imwrite(tmp_path / "f.tif", image.astype(np.float32))
    np.testing.assert_allclose(read_image(tmp_path / "f.tif"), image.astype(np.float32))
    tifffile.imwrite(tmp_path / "big.tif", (image * 7).astype(np.float32))
    with pytest.raises(ValueError, match="outside"):
        read_image(tmp_path / "big.tif")
    bad = image.astype(np.float32)
    bad[3, 4] = np.nan
    tifffile.imwrite(tmp_path / "nan.tif", bad)
    with pytest.raises(ValueError, match="NaN"):
        read_image(tmp_path / "nan.tif")


def test_rgb_refused_with_the_fix_and_converted_by_luminance(tmp_path):
    import imageio.v3 as iio

    rgb = np.zeros((8, 9, 3), np.uint8)
    rgb[..., 0] = 255
    rgb[..., 1] = 100
    iio.imwrite(tmp_path / "c.png", rgb)
    with pytest.raises(ValueError, match="as_gray=True"):
        read_image(tmp_path / "c.png")
    g = read_image(tmp_path / "c.png", as_gray=True)
    np.testing.assert_allclose(g, 0.299 + 0.587 * 100 / 255)
    rgba = np.concatenate([rgb, np.full((8, 9, 1), 255, np.uint8)], axis=-1)
    iio.imwrite(tmp_path / "c4.png", rgba)
    with pytest.raises(ValueError, match="RGBA"):
        read_image(tmp_path / "c4.png")


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tif"):
        read_image(tmp_path / "nope.tif")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(OSError, match="junk.png"):
        read_image(junk)


def test_write_errors(tmp_path, image):
    with pytest.raises(ValueError, match="bits"):
        write_image(tmp_path / "x.tif", image, bits=12)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        write_image(tmp_path / "x.tif", image * 2)
    with pytest.raises(ValueError, match="NaN"):
        write_image(tmp_path / "x.tif", np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="BMP"):
        write_image(tmp_path / "x.bmp", image, bits=16)
    with pytest.raises(ValueError, match="multi-page TIFF"):
        write_image(tmp_path / "x.png", np.stack([image, image]))
