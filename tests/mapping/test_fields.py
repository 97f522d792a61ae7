import numpy as np
import pytest
from PIL import Image

from mapping import Grid, gaussian_random_field, load_raster, resample_area


@pytest.mark.parametrize("shape", [(15, 15), (16, 16), (9, 14), (14, 9), (1, 7), (31, 20)])
def test_random_field_shapes_and_range(shape):
    g = Grid(*shape, 2.5)
    f = gaussian_random_field(g, np.random.default_rng(5))
    assert f.shape == shape
    assert f.min() >= 0.0 and f.max() <= 1.0
    if f.size > 1:
        assert f.min() == 0.0 and f.max() == 1.0


@pytest.mark.parametrize("shape", [(15, 15), (9, 14), (17, 23)])
def test_random_field_spectrum_is_real_for_odd_and_non_square_grids(shape):
    # If the amplitude broke the Hermitian symmetry (the reference's bug on odd sizes), the inverse FFT would
    # carry an imaginary part as large as the real one.
    rows, cols = shape
    noise = np.random.default_rng(0).standard_normal(shape)
    k = np.hypot(np.fft.fftfreq(rows)[:, None], np.fft.fftfreq(cols)[None, :])
    amp = np.where(k > 0, k, 1.0) ** -2.5 * (k > 0)
    spectral = np.fft.ifft2(np.fft.fft2(noise) * amp)
    assert np.abs(spectral.imag).max() < 1e-12 * np.abs(spectral.real).max()
    # and the generator implements exactly that synthesis
    g = Grid(rows, cols, 1.0)
    f = gaussian_random_field(g, np.random.default_rng(0))
    r = spectral.real
    np.testing.assert_allclose(f, (r - r.min()) / (r.max() - r.min()), atol=1e-12)


def test_random_field_power_law_slope():
    # Radially averaged power |F(k)|² of the synthesised field falls as k^(−2α).
    g = Grid(128, 96, 1.0)
    slopes = []
    for seed in range(4):
        f = gaussian_random_field(g, np.random.default_rng(seed), alpha=2.5)
        power = np.abs(np.fft.fft2(f - f.mean())) ** 2
        k = np.hypot(np.fft.fftfreq(128)[:, None], np.fft.fftfreq(96)[None, :])
        bins = np.logspace(np.log10(0.02), np.log10(0.3), 12)
        idx = np.digitize(k.ravel(), bins)
        kc, pc = [], []
        for i in range(1, len(bins)):
            sel = idx == i
            kc.append(k.ravel()[sel].mean())
            pc.append(power.ravel()[sel].mean())
        slopes.append(np.polyfit(np.log(kc), np.log(pc), 1)[0])
    assert np.mean(slopes) == pytest.approx(-5.0, abs=0.3)


def test_random_field_is_seeded():
    g = Grid(15, 15, 2.5)
    a = gaussian_random_field(g, np.random.default_rng(42))
    b = gaussian_random_field(g, np.random.default_rng(42))
    c = gaussian_random_field(g, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # about two thirds of cells at or above the ROI threshold, over many fields
    frac = np.mean([(gaussian_random_field(g, np.random.default_rng(s)) >= 0.4).mean() for s in range(200)])
    assert 0.5 < frac < 0.8


def test_area_resampling_down_and_up():
    src = np.arange(36, dtype=float).reshape(6, 6)
    down = resample_area(src, (3, 3))
    np.testing.assert_allclose(down[0, 0], src[:2, :2].mean())
    np.testing.assert_allclose(down.mean(), src.mean())
    up = resample_area(np.array([[1.0, 3.0]]), (1, 4))
    np.testing.assert_allclose(up, [[1.0, 1.0, 3.0, 3.0]])
    # non-integer ratio: 3 → 2 bins, each covering 1.5 source samples
    np.testing.assert_allclose(resample_area(np.array([[0.0, 3.0, 6.0]]), (1, 2)), [[1.0, 5.0]])


def test_load_npy_png_tiff_with_north_up_flip(tmp_path):
    import tifffile

    raster = np.zeros((30, 30))
    raster[:15, :] = 1.0  # north half hot (raster row 0 = north)
    g = Grid(15, 15, 2.5)
    np.save(tmp_path / "f.npy", raster)
    Image.fromarray((raster * 255).astype(np.uint8), mode="L").save(tmp_path / "f.png")
    Image.fromarray((raster * 65535).astype(np.uint16)).save(tmp_path / "f16.png")
    tifffile.imwrite(tmp_path / "f.tif", raster.astype(np.float32))
    for name in ("f.npy", "f.png", "f16.png", "f.tif"):
        field = load_raster(tmp_path / name, g)
        assert field.shape == (15, 15)
        # grid row 0 is the south edge → cold; the last rows (north) → hot
        np.testing.assert_allclose(field[:7], 0.0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(field[8:], 1.0, atol=1e-12, err_msg=name)


def test_bad_raster_files_give_one_line_errors(tmp_path):
    g = Grid(5, 5, 1.0)
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    np.save(tmp_path / "cube.npy", np.zeros((3, 3, 3)))
    np.save(tmp_path / "nan.npy", np.array([[0.0, np.nan], [1.0, 2.0]]))
    np.save(tmp_path / "text.npy", np.array([["a", "b"]]))
    Image.new("RGB", (4, 4)).save(tmp_path / "rgb.png")
    (tmp_path / "f.csv").write_text("1,2\n")
    cases = {
        "missing.npy": "no such file",
        "junk.png": "cannot be read",
        "cube.npy": "2-D",
        "nan.npy": "NaN",
        "text.npy": "real numbers",
        "rgb.png": "not grayscale",
        "f.csv": "unknown format",
    }
    for name, message in cases.items():
        with pytest.raises(ValueError, match=message) as info:
            load_raster(tmp_path / name, g)
        assert name in str(info.value) and "\n" not in str(info.value)
