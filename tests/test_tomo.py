"""Tomographic inputs (grindstack.tomo, grindstack.tomo_volume): DICOM series, NIfTI, NRRD
and TIFF written in the tests by pydicom, nibabel, pynrrd and tifffile with known spacing
and values; the shared CThead and stent through the readers; the workflow end to end."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import nibabel
import numpy as np
import pydicom
import pytest
import tifffile
import yaml
from pydicom.uid import JPEGBaseline8Bit
from tomo_files import box_volume, write_dicom_series, write_nifti, write_nrrd, write_tiff_claiming

from grindstack import config as gcfg
from grindstack import io as gio
from grindstack import mesh as M
from grindstack.io import InputError, read_image, read_volume_display, read_volume_tiff, tomo_kind
from grindstack.params import ThresholdParams
from grindstack.provenance import output_target, verify_provenance
from grindstack.tomo import probe_tomo, read_tomo
from grindstack.tomo.reading import resolve_spacing
from grindstack.tomo_volume import build_tomo_volume, prepare_tomo_array
from grindstack.volume import choose_threshold

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
SHEET_SCHEMA = REPO / "workflow" / "schemas" / "specimens.schema.yaml"
SPACING_MM = (1.5, 0.9, 1.1)  # z, y, x: every axis different, so a swapped axis shows
SPACING_UM = (1500.0, 900.0, 1100.0)


def _hu_volume():
    """A box of bone (700 HU) in air (-1000 HU), with a gradient so values are distinct."""
    vol = box_volume(shape=(12, 14, 16), box=((3, 9), (4, 11), (5, 13)), inside=700, outside=-1000)
    vol[:, 0, 0] = np.arange(-1024, -1024 + 12)  # the lowest value a CT stores, and then some
    return vol


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared dataset {path} is absent")
    return path


def _surface_mm3(vol, threshold, spacing_um_zyx):
    v, f = M.isosurface(vol, threshold, tuple(s / 1000.0 for s in spacing_um_zyx))
    return M.mesh_stats(v, f)["volume_mm3"]


# ----------------------------------------------------------------------------- DICOM


def test_dicom_spacing_and_hounsfield_units_from_the_header(tmp_path):
    hu = _hu_volume()
    write_dicom_series(tmp_path / "ct", hu, SPACING_MM, window=(-160, 240))
    assert tomo_kind(tmp_path / "ct") == "dicom"
    tv, spacing, source = read_tomo(tmp_path / "ct")
    assert tv.volume.dtype == np.int16 and tv.volume.shape == hu.shape
    np.testing.assert_array_equal(tv.volume, hu)  # RescaleIntercept -1024 applied, negatives kept
    assert tv.volume.min() == -1024 and tv.units == "HU"
    assert spacing == pytest.approx(SPACING_UM) and source == "header"
    assert tv.window == (-160.0, 240.0)


def test_dicom_order_comes_from_positions_not_file_names(tmp_path):
    hu = _hu_volume()
    hu[:, 2, 2] = np.arange(hu.shape[0]) * 10  # each slice tells its depth
    rng = np.random.default_rng(3)
    names = [f"IM{n:04d}" for n in rng.permutation(hu.shape[0])]  # no extension, shuffled numbers
    write_dicom_series(tmp_path / "ct", hu, SPACING_MM, names=names)
    assert sorted(names) != names
    tv, _, _ = read_tomo(tmp_path / "ct")
    np.testing.assert_array_equal(tv.volume[:, 2, 2], np.arange(hu.shape[0]) * 10)
    assert [p.name for p in tv.files] == names


def test_dicom_gap_is_an_error_naming_the_slices(tmp_path):
    hu = _hu_volume()
    z = [k * 1.5 for k in range(hu.shape[0])]
    z[6:] = [v + 1.5 for v in z[6:]]  # slice 6 missing: a 3 mm step between files 5 and 6
    write_dicom_series(tmp_path / "ct", hu, SPACING_MM, positions_mm=z)
    with pytest.raises(InputError, match=r"not evenly spaced .*slice_0005.dcm -> slice_0006.dcm: 3 mm"):
        read_tomo(tmp_path / "ct")


def test_dicom_uneven_spacing_is_an_error(tmp_path):
    hu = _hu_volume()
    z = [k * 1.5 for k in range(hu.shape[0])]
    z[3] += 0.2
    write_dicom_series(tmp_path / "ct", hu, SPACING_MM, positions_mm=z)
    with pytest.raises(InputError, match=r"slice_0002.dcm -> slice_0003.dcm: 1.7 mm; slice_0003.dcm -> "
                                         r"slice_0004.dcm: 1.3 mm"):
        read_tomo(tmp_path / "ct")


def test_dicom_folder_with_two_series_is_an_error(tmp_path):
    hu = _hu_volume()
    write_dicom_series(tmp_path / "ct", hu[:4], SPACING_MM, names=[f"a{k}.dcm" for k in range(4)])
    write_dicom_series(tmp_path / "ct", hu[:4], SPACING_MM, names=[f"b{k}.dcm" for k in range(4)])
    with pytest.raises(InputError, match=r"holds 2 DICOM series"):
        read_tomo(tmp_path / "ct")


def test_undecodable_dicom_pixels_name_the_file_and_transfer_syntax(tmp_path):
    files = write_dicom_series(tmp_path / "ct", _hu_volume(), SPACING_MM)
    ds = pydicom.dcmread(files[3])
    ds.file_meta.TransferSyntaxUID = JPEGBaseline8Bit  # says JPEG, holds raw bytes
    ds.PixelData = pydicom.encaps.encapsulate([b"not a jpeg"])
    ds.save_as(files[3])
    with pytest.raises(InputError, match=r"slice_0003.dcm: its pixel data cannot be decoded \(transfer syntax JPEG"):
        read_tomo(tmp_path / "ct")


@pytest.mark.parametrize("drift_mm", [0.8, -0.8])
def test_gantry_tilted_dicom_is_resampled_onto_its_true_geometry(tmp_path, drift_mm):
    """A box imaged by a tilted gantry: slice k's ImagePositionPatient is 0.8 mm (one row of
    0.8 mm) further along y, so the stored slices show the box sheared, one row per slice.
    Read back, the box is a box again, at its true place on a grid tall enough for every
    slice; the tilt (atan(0.8 / 1.5) = 28.07°) is logged and recorded. With
    tomography.gantry_tilt refuse, the error names the angle."""
    n, h, w = 8, 10, 12
    true = box_volume(shape=(n, h + n - 1, w), box=((2, 6), (7, 10), (3, 8)), inside=700, outside=-1000)
    # what the scanner stores: slice k sees the grid's rows from k (from 7 - k when moving up)
    rows = np.arange(h)[:, None] + (np.arange(n) if drift_mm > 0 else (n - 1) - np.arange(n))
    stored = np.stack([true[k, rows[:, k]] for k in range(n)])
    write_dicom_series(tmp_path / "ct", stored, (1.5, 0.8, 1.1), drift_mm_yx=(drift_mm, 0.0))
    tv, spacing, _ = read_tomo(tmp_path / "ct")
    np.testing.assert_array_equal(tv.volume, true)
    assert spacing == pytest.approx((1500.0, 800.0, 1100.0))
    tilt = tv.record["gantry_tilt"]
    assert tilt["angle_deg"] == pytest.approx(np.degrees(np.arctan(0.8 / 1.5)), abs=1e-3)
    assert tilt["corrected"] and tilt["grid_origin_px_yx"] == [0 if drift_mm > 0 else -(n - 1), 0]
    assert any("gantry-tilted by 28.07°" in note for note in tv.notes)
    with pytest.raises(InputError, match=r"ct: the series is gantry-tilted by 28.07° \(ImagePositionPatient moves "
                                         r"-?0.8 mm in y .*set tomography.gantry_tilt: correct"):
        read_tomo(tmp_path / "ct", gantry_tilt="refuse")


@pytest.mark.parametrize("tilt", ["drift", "tilted rows"])
def test_gantry_tilt_of_a_fraction_of_a_pixel_gives_a_round_ball_at_its_place(tmp_path, tilt):
    """A ball (r 5 mm at x 6, y 10, z 9 mm) on 1 mm slices of 0.5 mm pixels from a tilted
    gantry, written the two ways scanners do: rows along y with ImagePositionPatient drifting
    0.35 mm (0.7 px) per slice in y (19.3°), or the rows' direction tilted by 20° about x with
    the positions moving along z only (the table). Stored, its section is a slanted ellipse;
    read, the ball is round again (no z-y correlation), with as many voxels (2 %), and its
    centre maps back to the true world point (0.1 mm)."""
    n, h, w, d = 16, 44, 24, 0.5
    a = np.radians(20) if tilt == "tilted rows" else 0.0
    row, col = np.array([1.0, 0, 0]), np.array([0, np.cos(a), np.sin(a)])
    drift = 0.35 if tilt == "drift" else 0.0
    k, i, j = np.meshgrid(np.arange(n), np.arange(h), np.arange(w), indexing="ij")
    world = (k[..., None] * np.array([0, drift, 1.0]) + i[..., None] * d * col + j[..., None] * d * row)
    stored = np.where(((world - [6, 10, 9]) ** 2).sum(-1) <= 25, 700, -1000).astype(np.int16)
    write_dicom_series(tmp_path / "ct", stored, (1.0, d, d), drift_mm_yx=(drift, 0.0), orientation=(*row, *col))
    tv, spacing, _ = read_tomo(tmp_path / "ct")
    assert tv.record["gantry_tilt"]["angle_deg"] == pytest.approx(20.0 if a else np.degrees(np.arctan(0.35)), abs=0.01)
    zs, ys, _ = np.nonzero(stored > -150)
    assert np.corrcoef(zs, ys)[0, 1] < -0.3  # stored: slanted
    zz, yy, xx = np.nonzero(tv.volume > -150)
    assert abs(np.corrcoef(zz, yy)[0, 1]) < 0.02 and zz.size == pytest.approx(zs.size, rel=0.02)
    y0 = tv.record["gantry_tilt"]["grid_origin_px_yx"][0]
    centre = (zz.mean() * spacing[0] / 1000 * np.cross(row, col) + (yy.mean() + y0) * d * col + xx.mean() * d * row)
    np.testing.assert_allclose(centre, [6, 10, 9], atol=0.1)  # a fifth of a pixel (uncorrected: ~3 mm off in y)


def test_dicom_header_claiming_more_pixels_than_it_holds_names_the_file(tmp_path, monkeypatch):
    """Rows and Columns of 60000 over 16 x 14 pixels of data: an error naming the file
    before the 80 GiB array is allocated, at planning (probe) and in the job; a claim within
    the file but over OpenImageIO's image size limit names the limit."""
    files = write_dicom_series(tmp_path / "ct", _hu_volume(), SPACING_MM)
    for f in files:
        ds = pydicom.dcmread(f)
        ds.Rows = ds.Columns = 60000
        ds.save_as(f)
    match = r"slice_0000.dcm: its header claims 60000×60000 pixels × 1 sample\(s\) × 16 bits = 7,200,000,000 bytes"
    with pytest.raises(InputError, match=match + r" of pixel data, but the file holds only 448 bytes"):
        read_tomo(tmp_path / "ct")
    with pytest.raises(InputError, match=match):
        probe_tomo(tmp_path / "ct")
    write_dicom_series(tmp_path / "ok", _hu_volume(), SPACING_MM)
    monkeypatch.setattr("grindstack.io.images.image_size_limit_mb", lambda: 0)  # where check_claimed_size looks it up
    with pytest.raises(InputError, match=r"ok: the header claims 12 slices of 14×16 pixels .* more than the limit of "
                                         r"0 MiB \(OpenImageIO's limits:imagesize_MB"):
        read_tomo(tmp_path / "ok")


# ----------------------------------------------------------------------------- spacing


def test_sheet_spacing_disagreeing_with_the_header_is_an_error_naming_both(tmp_path):
    write_dicom_series(tmp_path / "ct", _hu_volume(), SPACING_MM)
    with pytest.raises(InputError, match=r"slice_spacing_um 1600 µm disagrees with the file's header \(1500 µm"):
        read_tomo(tmp_path / "ct", slice_spacing_um=1600)
    with pytest.raises(InputError, match=r"pixel_size_um 900 µm disagrees with the file's header \(1100 µm"):
        read_tomo(tmp_path / "ct", pixel_size_um=900)  # y is 900, x is 1100: one pixel size cannot be both
    _, spacing, source = read_tomo(tmp_path / "ct", slice_spacing_um=1510)  # within 1 %
    assert spacing == pytest.approx(SPACING_UM) and source == "header and sheet"


def test_sheet_spacing_fills_a_header_without_one():
    assert resolve_spacing(None, slice_spacing_um=50, pixel_size_um=20, where="x") == ((50.0, 20.0, 20.0), "sheet")
    with pytest.raises(InputError, match="has no voxel spacing; fill the sheet columns"):
        resolve_spacing(None, slice_spacing_um=None, pixel_size_um=None, where="x")


# ----------------------------------------------------------------------------- NIfTI, NRRD, TIFF


def test_nifti_keeps_int16_and_spacing(tmp_path):
    hu = _hu_volume()
    p = write_nifti(tmp_path / "ct.nii.gz", hu, SPACING_MM)
    assert tomo_kind(p) == "nifti"
    tv, spacing, _ = read_tomo(p)
    assert tv.volume.dtype == np.int16
    np.testing.assert_array_equal(tv.volume, hu)  # (x, y, z) on disk, (z, y, x) here
    assert spacing == pytest.approx(SPACING_UM)


def test_nifti_stored_mirrored_or_turned_gives_the_same_volume(tmp_path):
    """One asymmetric object stored with a positive (RAS, LPS) and a negative determinant
    (LAS: x mirrored; ARS: x and y swapped; RAI): each file's affine puts the marked voxel at
    the same world point, and each is read back as the same RAS+ volume (and so the same
    mesh), its stored orientation recorded. A header without orientation is read as stored."""
    vol = np.zeros((4, 5, 6), np.int16)
    vol[1, 2, 3], vol[0, 0, 0], vol[3, 4, 1] = 7, 1, 2  # no symmetry: a mirror image differs
    world = np.array([3 * 1.1, 2 * 0.9, 1 * 1.5])  # the voxel of 7 (x, y, z mm)
    for axes in ("RAS", "LAS", "ARS", "LPS", "RAI"):
        p = write_nifti(tmp_path / f"v_{axes}.nii.gz", vol, SPACING_MM, axes=axes)
        img = nibabel.load(p)
        ijk = np.argwhere(np.asarray(img.dataobj) == 7)[0]
        np.testing.assert_allclose(img.affine[:3, :3] @ ijk + img.affine[:3, 3], world, atol=1e-6)
        assert (np.linalg.det(img.affine[:3, :3]) < 0) == (axes in ("LAS", "ARS", "RAI"))
        tv, spacing, _ = read_tomo(p)
        np.testing.assert_array_equal(tv.volume, vol)
        assert spacing == pytest.approx(SPACING_UM)
        assert tv.record["orientation"]["stored"] == axes and tv.record["orientation"]["volume"] == "RAS"
    assert tv.record["orientation"]["determinant"] == "negative" and tv.record["orientation"]["reversed"] == ["k"]
    img = nibabel.load(tmp_path / "v_LAS.nii.gz")
    img.set_sform(None, code=0)
    img.set_qform(None, code=0)
    nibabel.save(img, str(tmp_path / "bare.nii.gz"))
    tv, _, _ = read_tomo(tmp_path / "bare.nii.gz")
    np.testing.assert_array_equal(tv.volume, vol[:, :, ::-1])  # no orientation: as stored
    assert tv.record["orientation"]["stored"] is None


def test_nan_and_inf_voxels_are_refused_or_set_to_the_minimum(tmp_path):
    vol = (_hu_volume() / 1000.0).astype(np.float32)
    vol[0, 1, 1:4] = np.nan
    vol[5, 5, 5], vol[6, 6, 6] = np.inf, -np.inf
    p = write_nifti(tmp_path / "recon.nii.gz", vol, SPACING_MM)
    with pytest.raises(InputError, match=r"recon.nii.gz: 5 of 2,688 voxels are not finite \(3 NaN, 2 ±inf\); .* set "
                                         r"tomography.non_finite: minimum"):
        read_tomo(p)
    out = tmp_path / "vol"
    summary = build_tomo_volume(p, out / "v.tif", out / "v.nrrd", out / "v.json", tomography={"non_finite": "minimum"})
    got, _ = read_volume_tiff(out / "v.tif")
    bad = ~np.isfinite(vol)
    assert np.isfinite(got).all() and (got[bad] == -1.024).all()
    np.testing.assert_array_equal(got[~bad], vol[~bad])
    assert summary["reading"]["non_finite"] == {"voxels": 5, "nan": 3, "inf": 2, "set_to": pytest.approx(-1.024)}
    assert summary["grey_range"] == [pytest.approx(-1.024), pytest.approx(0.7)]


def test_tiff_stack_header_claiming_100000_squared_is_refused_as_photos_are(tmp_path):
    """A few hundred bytes whose pages claim 100000 x 100000 int16 pixels: read as a
    tomographic stack (no spacing columns), it is refused with the photo path's message, at
    planning (probe) and in the job, before anything is allocated."""
    p = write_tiff_claiming(tmp_path / "huge.tif", 100000, 100000)
    assert p.stat().st_size < 1000
    assert gcfg.row_input_kind({"raw_dir": str(p)}) == "tiff"
    match = r"huge.tif: not a readable image \(tiff header claims a 19073 MB image from a \d+ byte file"
    with pytest.raises(InputError, match=match):
        gio.image_info(p)  # the photo path
    with pytest.raises(InputError, match=match + r".*export the stack again"):
        read_tomo(p)
    with pytest.raises(InputError, match=match):
        probe_tomo(p)


def test_nrrd_keeps_float32_and_spacing(tmp_path):
    vol = (_hu_volume() / 1000.0).astype(np.float32)
    p = write_nrrd(tmp_path / "recon.nrrd", vol, SPACING_MM)
    tv, spacing, _ = read_tomo(p)
    assert tv.volume.dtype == np.float32
    np.testing.assert_array_equal(tv.volume, vol)
    assert spacing == pytest.approx(SPACING_UM)


def test_imagej_tiff_spacing_and_float_pixels(tmp_path):
    vol = (_hu_volume() / 1000.0).astype(np.float32)
    p = tmp_path / "recon.tif"
    tifffile.imwrite(p, vol, imagej=True, resolution=(1 / 0.9, 1 / 1.1),  # pixels per mm: x 0.9, y 1.1 mm
                     metadata={"spacing": 1.5, "unit": "mm", "axes": "ZYX"})
    tv, spacing, _ = read_tomo(p)
    assert tv.volume.dtype == np.float32
    assert spacing == pytest.approx((1500.0, 1100.0, 900.0))
    assert gcfg.input_kind(p) == "tiff"  # float pixels: read as one volume, not page by page


def test_calibrated_unsigned_tiff_without_sheet_spacing_is_read_as_a_volume(tmp_path):
    vol = (_hu_volume() + 1024).astype(np.uint16)
    p = tmp_path / "stack.tif"
    tifffile.imwrite(p, vol, imagej=True, resolution=(1 / 0.9, 1 / 0.9), metadata={"spacing": 1.5, "unit": "mm"})
    assert gcfg.input_kind(p) is None  # unsigned: pages are slices when the sheet gives the spacing ...
    assert gcfg.row_input_kind({"raw_dir": str(p), "slice_spacing_um": 50.0, "pixel_size_um": 20.0}) is None
    assert gcfg.row_input_kind({"raw_dir": str(p)}) == "tiff"  # ... and one calibrated volume when it does not
    tv, spacing, source = read_tomo(p)
    assert tv.volume.dtype == np.uint16 and spacing == pytest.approx((1500.0, 900.0, 900.0)) and source == "header"


# ----------------------------------------------------------------------------- the volume and the threshold


def test_volume_and_threshold_in_hounsfield_units(tmp_path):
    hu = _hu_volume()
    write_dicom_series(tmp_path / "ct", hu, SPACING_MM)
    out = tmp_path / "vol"
    out.mkdir()
    summary = build_tomo_volume(tmp_path / "ct", out / "whole.tif", out / "whole.nrrd", out / "whole.json")
    vol, spacing = read_volume_tiff(out / "whole.tif")
    assert vol.dtype == np.int16 and vol.min() == -1024
    np.testing.assert_array_equal(vol, hu)
    assert spacing == pytest.approx(SPACING_UM)
    assert summary["invert"] is False and summary["flatten_sigma_px"] == 0 and summary["register_method"] == "none"
    window, values = read_volume_display(out / "whole.tif")
    assert values == "HU" and window[0] < window[1]
    t = choose_threshold(out / "whole.tif", out / "t.json", out / "h.png", out / "c.png", ThresholdParams(value=226))
    doc = json.loads((out / "t.json").read_text())
    assert t == 226 and doc["units"] == "HU" and doc["grey_range"] == [-1024, 700]
    assert doc["fraction_above"] == pytest.approx(6 * 7 * 8 / hu.size)
    assert (out / "h.png").stat().st_size > 1000 and (out / "c.png").stat().st_size > 1000


def test_tomographic_volume_as_ome_zarr_in_hounsfield_units(tmp_path):
    """The tomographic volume's OME-Zarr (what threshold and mesh read): the TIFF's int16 HU
    voxels at level 0, the voxel size in µm, the display window and units; the threshold
    from it is the TIFF's."""
    from grindstack import omezarr

    hu = _hu_volume()
    write_dicom_series(tmp_path / "ct", hu, SPACING_MM)
    out = tmp_path / "vol"
    zarr_path = out / "whole.ome.zarr"
    summary = build_tomo_volume(tmp_path / "ct", out / "whole.tif", out / "whole.nrrd", out / "whole.json",
                                out_zarr=zarr_path)
    vol, spacing = read_volume_tiff(out / "whole.tif")
    level, zspacing = omezarr.open_volume(zarr_path, 0)
    assert level.dtype == np.int16 and zspacing == pytest.approx(spacing)
    np.testing.assert_array_equal(level[...], vol)
    assert omezarr.volume_display(zarr_path) == read_volume_display(out / "whole.tif")
    assert summary["ome_zarr"] == str(zarr_path) and summary["levels"][0]["shape_zyx"] == list(vol.shape)
    assert json.loads((out / "whole.json").read_text())["levels"] == summary["levels"]
    docs = []
    for src, d in ((out / "whole.tif", "t"), (zarr_path, "z")):
        choose_threshold(src, out / d / "t.json", out / d / "h.png", out / d / "c.png", ThresholdParams(value=226))
        docs.append(json.loads((out / d / "t.json").read_text()))
    assert {k: v for k, v in docs[0].items() if k != "qc"} == {k: v for k, v in docs[1].items() if k != "qc"}
    assert docs[1]["units"] == "HU" and docs[1]["window"] == list(read_volume_display(out / "whole.tif")[0])


def test_average_down_keeps_the_type():
    hu = _hu_volume()
    out = prepare_tomo_array(hu, invert=False, flatten_sigma_px=0, xy_factor=2, z_factor=2, dissection=None)
    assert out.dtype == np.int16 and out.shape == (6, 7, 8)
    assert out[2, 3, 4] == 700 and out[0, 6, 7] == -1000


def test_only_auto_or_none_registration(tmp_path):
    write_dicom_series(tmp_path / "ct", _hu_volume(), SPACING_MM)
    with pytest.raises(InputError, match="register_method 'intensity' is not available for a tomographic input"):
        build_tomo_volume(tmp_path / "ct", tmp_path / "a.tif", tmp_path / "a.nrrd", tmp_path / "a.json",
                          register_method="intensity")


# ----------------------------------------------------------------------------- the sheet


def test_sheet_needs_only_specimen_raw_dir_and_threshold_for_tomography(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_dicom_series(tmp_path / "ct", _hu_volume(), SPACING_MM)
    write_nifti(tmp_path / "ct.nii.gz", _hu_volume(), SPACING_MM)
    (tmp_path / "photos").mkdir()
    sheet = tmp_path / "s.tsv"
    sheet.write_text("specimen\traw_dir\tthreshold\nd\tct\t-400\nn\tct.nii.gz\t226\n")
    rows = gcfg.load_sheet(sheet, SHEET_SCHEMA)
    assert rows["d"]["threshold"] == "-400"
    cfg = gcfg.validate_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()),
                               REPO / "workflow" / "schemas" / "config.schema.yaml")
    p = gcfg.specimen_params(cfg, rows["d"])
    assert p["tomo"]["kind"] == "dicom" and p["threshold"]["value"] == -400.0
    assert p["units"] == {"slice_spacing_um": None, "pixel_size_um": None}
    sheet.write_text("specimen\traw_dir\tthreshold\np\tphotos\t100\n")
    with pytest.raises(InputError, match=r"missing required column\(s\) slice_spacing_um, pixel_size_um"):
        gcfg.load_sheet(sheet, SHEET_SCHEMA)


# ----------------------------------------------------------------------------- shared real scans


def test_cthead_as_dicom_series_gives_the_direct_array_surface(tmp_path):
    files = sorted(_need(DATA / "cthead").glob("CThead_*.png"))
    raw = np.stack([read_image(p)[:, :, 0] for p in files]).astype(np.int32)  # 0..3272
    hu = (raw - 1024).astype(np.int16)  # as a scanner stores it: HU with intercept -1024
    write_dicom_series(tmp_path / "cthead", hu, (2.0, 1.0, 1.0))
    tv, spacing, _ = read_tomo(tmp_path / "cthead")
    assert tv.volume.dtype == np.int16 and spacing == pytest.approx((2000.0, 1000.0, 1000.0))
    direct = _surface_mm3(raw.astype(np.uint16), 1400, (2000.0, 1000.0, 1000.0))  # bone
    through = _surface_mm3(tv.volume, 1400 - 1024, spacing)  # the same level in HU
    assert direct > 1e5
    assert through == pytest.approx(direct, rel=0.01)


def test_stent_as_nrrd_and_tiff_gives_the_direct_array_surface(tmp_path):
    vol, _ = read_volume_tiff(_need(DATA / "stent" / "stent.tif"))
    direct = _surface_mm3(vol, 350, (1000.0, 1000.0, 1000.0))
    p = write_nrrd(tmp_path / "stent.nrrd", vol, (1.0, 1.0, 1.0))
    tv, spacing, _ = read_tomo(p)
    assert spacing == pytest.approx((1000.0, 1000.0, 1000.0))
    assert _surface_mm3(tv.volume, 350, spacing) == pytest.approx(direct, rel=0.01)
    tv, spacing, _ = read_tomo(DATA / "stent" / "stent.tif", slice_spacing_um=1000, pixel_size_um=1000)
    assert tv.volume.shape == (256, 128, 128)
    assert _surface_mm3(tv.volume, 350, spacing) == pytest.approx(direct, rel=0.01)


# ----------------------------------------------------------------------------- the workflow


def test_verify_names_the_zarr_store_a_changed_input_went_into(tmp_path):
    """A volume's provenance lists ``<recon>.ome.zarr/.zattrs`` first among its outputs;
    Snakemake's --forcerun takes only outputs, so verify names the store (a directory output)."""
    (tmp_path / "ct.nrrd").write_bytes(b"now")
    prov = tmp_path / "results" / "sp" / "volume" / "whole.provenance.json"
    prov.parent.mkdir(parents=True)
    prov.write_text(json.dumps({"inputs": [{"path": "ct.nrrd", "sha256": "0" * 64}],
                                "outputs": [{"path": "results/sp/volume/whole.ome.zarr/.zattrs"},
                                            {"path": "results/sp/volume/whole.tif"}]}))
    out = verify_provenance(tmp_path / "results", workdir=tmp_path)
    assert out["differ"][0]["products"] == ["results/sp/volume/whole.ome.zarr"]
    assert output_target("results/sp/volume/whole.tif") == "results/sp/volume/whole.tif"
    assert output_target("results/sp/volume/slabs/whole/0000.zarr/0/c/0") == "results/sp/volume/slabs/whole/0000.zarr"


def _smk(workdir, *args):
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(workdir), *args]
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=workdir)


def test_workflow_meshes_dicom_nifti_and_nrrd_in_mm(tmp_path):
    """Only specimen, raw_dir and threshold in the sheet: a box of 16 x 20 x 24 voxels of
    1.5 x 0.9 x 1.1 mm (z, y, x) becomes a 26.4 x 18 x 24 mm (x, y, z) mesh."""
    vol = box_volume(shape=(24, 30, 36), box=((4, 20), (5, 25), (6, 30)), inside=700, outside=-1000)
    write_dicom_series(tmp_path / "ct_dicom", vol, SPACING_MM)
    write_nifti(tmp_path / "ct.nii.gz", vol, SPACING_MM)
    write_nrrd(tmp_path / "ct.nrrd", (vol / 1000.0).astype(np.float32), SPACING_MM)
    (tmp_path / "config").mkdir()
    (tmp_path / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tthreshold\ndcm\tct_dicom\t-150\nnii\tct.nii.gz\t-150\nnrd\tct.nrrd\t-0.15\n")
    shutil.copy(REPO / ".test" / "config" / "config.yaml", tmp_path / "config" / "config.yaml")
    cfg = yaml.safe_load((tmp_path / "config" / "config.yaml").read_text())
    cfg.update(simulate={}, dissections={}, assemblies={})
    (tmp_path / "config" / "config.yaml").write_text(yaml.safe_dump(cfg))
    # what the test reads (no turntables or side-by-side videos: Blender renders a mesh the
    # same whatever its input); the dicom series also through the X-ray, the viewer and its QC page
    targets = [f"results/{sp}/{f}" for sp in ("dcm", "nii", "nrd") for f in ("mesh/whole_stats.json", "video/slices.mp4")]
    targets += ["results/dcm/render/whole_xray.mp4", "results/dcm/viewer.html", "results/dcm/qc.json"]
    r = _smk(tmp_path, "--cores", "2", *targets)
    assert r.returncode == 0, r.stderr[-4000:]
    for sp in ("dcm", "nii", "nrd"):
        stats = json.loads((tmp_path / "results" / sp / "mesh" / "whole_stats.json").read_text())
        assert stats["watertight"] and stats["components"] == 1
        assert stats["volume_mm3"] == pytest.approx(24 * 0.9 * 20 * 1.1 * 16 * 1.5, rel=0.01)
        np.testing.assert_allclose(stats["bbox_mm"]["size"], [26.4, 18.0, 24.0], atol=0.5)
        meta = json.loads((tmp_path / "results" / sp / "volume" / "whole.json").read_text())
        assert meta["spacing_source"] == "header" and meta["register_method"] == "none"
        assert (tmp_path / "results" / sp / "video" / "slices.mp4").stat().st_size > 0
        assert not (tmp_path / "results" / sp / "registered").exists()
    assert json.loads((tmp_path / "results" / "dcm" / "volume" / "whole.json").read_text())["dtype"] == "int16"
    assert json.loads((tmp_path / "results" / "nrd" / "volume" / "whole.json").read_text())["dtype"] == "float32"
    log = (tmp_path / "results" / "logs" / "tomo_volume" / "dcm" / "whole.log").read_text()
    assert "registration: none" in log and "invert: False (auto" in log
    # the viewer's slice layer is made from the OME-Zarr (a z chunk at a time), one slice per voxel layer
    prov = json.loads((tmp_path / "results" / "dcm" / "viewer.provenance.json").read_text())
    assert any(i["path"].startswith("results/dcm/volume/whole.ome.zarr/") for i in prov["inputs"])
    html = (tmp_path / "results" / "dcm" / "viewer.html").read_text()
    assert html.count("slice 23") >= 1 and "slice 24" not in html
    # a changed input: verify names the volume's store, an output that --forcerun accepts
    write_nrrd(tmp_path / "ct.nrrd", (vol / 999.0).astype(np.float32), SPACING_MM)
    v = subprocess.run([sys.executable, "-m", "grindstack", "verify"], cwd=tmp_path, capture_output=True, text=True)
    assert v.returncode == 1 and "CHANGED: ct.nrrd differs" in v.stdout, v.stdout + v.stderr
    forcerun = v.stdout[v.stdout.index("--forcerun"):].split()[1:]
    assert forcerun == ["results/nrd/volume/whole.ome.zarr"], v.stdout
    r = _smk(tmp_path, "-n", "--forcerun", *forcerun)
    assert r.returncode == 0 and "tomo_volume" in r.stdout + r.stderr, r.stdout[-3000:] + r.stderr[-3000:]
    # a sheet spacing that disagrees with the header stops the job, naming both; so does a
    # gantry-tilted series under tomography.gantry_tilt: refuse (the config reaches the job)
    write_dicom_series(tmp_path / "ct_tilt", vol[:4], SPACING_MM, drift_mm_yx=(0.8, 0.0))
    (tmp_path / "config" / "config.yaml").write_text(yaml.safe_dump({**cfg, "tomography": {"gantry_tilt": "refuse"}}))
    (tmp_path / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tthreshold\tpixel_size_um\ndcm\tct_dicom\t-150\t500\ntlt\tct_tilt\t-150\t\n")
    r = _smk(tmp_path, "--cores", "1", "--keep-going", "--forcerun", "tomo_volume", "results/dcm/volume/whole.tif",
             "results/tlt/volume/whole.tif")
    assert r.returncode != 0
    assert "pixel_size_um 500 µm disagrees with the file's header (900 µm" in r.stderr + r.stdout
    assert "ct_tilt: the series is gantry-tilted by 28.07°" in r.stderr + r.stdout
