"""The project a run works on (grindstack.project): raw inputs and their identity, the checks
before any job, resource models, part lists and targets — without Snakemake."""

import os
from pathlib import Path

import nrrd
import numpy as np
import pytest
import tifffile
from tomo_files import box_volume, write_nrrd

from grindstack.io import InputError, write_image
from grindstack.project import Project, fingerprint, list_masks, list_raw_folder, parse_part

REPO = Path(__file__).resolve().parents[1]
SCHEMAS = REPO / "workflow" / "schemas"
HEADER = "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\n"


def _photos(folder: Path, n: int, value: int, shape=(30, 50, 3)) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(value)
    for i in range(n):
        write_image(folder / f"s{i + 1:03d}.png", rng.integers(0, 255, shape, dtype=np.uint8))
    return folder


def _project(tmp_path: Path, rows: list[str], extra: dict | None = None) -> Project:
    """A project in tmp_path (the working folder: sheet paths are relative to it)."""
    sheet = tmp_path / "specimens.tsv"
    sheet.write_text(HEADER + "".join(r + "\n" for r in rows), encoding="utf-8")
    config = {"specimens": str(sheet), **(extra or {})}
    return Project.load(config, SCHEMAS)


@pytest.fixture()
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_raw_folder_listing_skips_hidden_system_and_non_image_files(tmp_path):
    d = _photos(tmp_path / "raw", 3, 1)
    (d / ".DS_Store").write_bytes(b"x")
    (d / "Thumbs.db").write_bytes(b"x")
    (d / "notes.txt").write_text("x")
    (d / "sub.png").mkdir()
    names = [Path(p).name for p, _, _ in list_raw_folder(d)]
    assert names == ["s001.png", "s002.png", "s003.png"]


def test_raw_digest_changes_with_the_photos_even_with_an_older_time(workdir):
    _photos(workdir / "raw", 3, 1)
    p = _project(workdir, ["a\traw\t40\t40"])
    before = p.raw_digest("a")
    assert before.startswith("3 files ")
    photo = workdir / "raw" / "s002.png"
    st = photo.stat()
    os.utime(photo, ns=(st.st_atime_ns, st.st_mtime_ns - 10**9))  # a copy with an older time
    assert Project(p.config, p.specimens).raw_digest("a") != before


def test_registration_takes_the_photo_folder_and_slabs_without_masks_take_none(workdir):
    _photos(workdir / "raw", 30, 1)
    p = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 5}})
    # the folder, not its 30 photos (each input file costs Snakemake per job); they are in raw_digest
    assert p.raw_folder("a") == "raw" and len(p.raw_inputs("a")) == 30
    assert all(p.slab_mask_inputs("a", "whole", s) == [] for s in p.slabs("a"))
    # a mask written later (within the same project) reaches its own slab only
    write_image(workdir / "retouch" / "a" / f"{p.slice_names('a')[7]}.png", np.zeros((2, 2, 3), np.uint8))
    assert [s for s in p.slabs("a") if p.slab_mask_inputs("a", "whole", s)] == ["0001"]


def test_multi_page_tiff_is_one_file_with_its_pages_as_slices(workdir):
    tifffile.imwrite(workdir / "stack.tif", np.zeros((7, 20, 30), np.uint16))
    p = _project(workdir, ["ct\tstack.tif\t40\t40"])
    assert p.raw_files("ct") == ("stack.tif",)
    assert p.n_slices("ct") == 7
    assert p.specimen_shape("ct") == (7, 20, 30, 1, 2)


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: None, "does not exist; fix the raw_dir column"),
        (lambda d: _photos(d / "raw", 1, 1), "has 1 slice"),
        (lambda d: (d / "raw").mkdir(), "holds no slice images"),
        (lambda d: (d / "raw").write_text("x"), "is a single extension-less file"),
    ],
)
def test_bad_raw_dirs_are_refused_before_any_job(workdir, setup, message):
    setup(workdir)
    with pytest.raises(InputError, match=message) as e:
        _project(workdir, ["a\traw\t40\t40"])
    assert "specimen 'a'" in str(e.value)


def test_resource_models_from_the_real_size(workdir):
    # 120 slices of 1000 x 2000 px colour: the size comes from the first photo's header
    _photos(workdir / "raw", 120, 1, shape=(2, 2, 3))
    write_image(workdir / "raw" / "s001.png", np.zeros((1000, 2000, 3), np.uint8))
    p = _project(workdir, ["a\traw\t40\t40"], {"volume": {"xy_factor": 2}})
    assert p.slice_mb("a") == pytest.approx(6.0)
    assert p.volume_mb("a") == pytest.approx(120 * 2.0 / 4)  # one channel, xy halved
    # slabs of 50 slices (the default): 50, 50 and the last 20
    assert p.slabs("a") == ["0000", "0001", "0002"]
    assert [len(p.slab_positions("a", s)) for s in p.slabs("a")] == [50, 50, 20]
    assert p.mem_mb("register_fit", "a", "0000") == 500 + 40 * 6
    assert p.mem_mb("volume_slab", "a", "0000") == int(500 + 3 * 25 + 20 * 6)
    assert p.mem_mb("volume_slab", "a", "0002") == int(500 + 3 * 10 + 20 * 6)
    # the gather streams slab by slab: bounded by the largest slab, not the specimen
    assert p.mem_mb("volume", "a") == int(600 + 4 * 25)
    assert p.mem_mb("mesh", "a") == int(800 + 16 * 5 + 3 * 60)  # mesh.downsample 1: slabs of 16 M voxels, the mesh
    # minutes: photos of 6 MB count 2.5 times a 1000x800 photo
    assert p.runtime_min("register_fit", "a", "0000") == 5 + int(50 * 2.5 // 60)
    assert p.runtime_min("register_fit", "a", "0002") == 5 + int(20 * 2.5 // 60)
    assert p.runtime_min("mesh", "a") == 10 + int(120 * 2.5 // 50)
    # three slabs: registered in five phases of jobs, not in one
    assert not p.registers_in_one_job("a")


def test_a_stack_that_fits_one_slab_registers_in_one_job(workdir):
    _photos(workdir / "raw", 50, 1, shape=(8, 10, 3))
    _photos(workdir / "long", 51, 1, shape=(8, 10, 3))
    p = _project(workdir, ["a\traw\t40\t40", "b\tlong\t40\t40"], {"scale": {"one_job_mpx": 0}})
    # 50 slices, slabs of 50: one slab, one job (register_single); 51: two slabs, the phases
    assert p.slabs("a") == ["0000"] and p.registers_in_one_job("a")
    assert p.slabs("b") == ["0000", "0001"] and not p.registers_in_one_job("b")
    # at the default scale.one_job_mpx (100) the 51 small photos (80 px each) are one job too;
    # at 0.004 Mpx in all a limit just under them splits them again
    assert _project(workdir, ["b\tlong\t40\t40"], {}).registers_in_one_job("b")
    assert not _project(workdir, ["b\tlong\t40\t40"], {"scale": {"one_job_mpx": 51 * 80 / 1e6 * 0.99}}
                        ).registers_in_one_job("b")
    # the one job holds what the largest phase does (a fit's photos in flight, the plan's footprints)
    slice_mb = p.slice_mb("a")
    assert p.mem_mb("register_single", "a") == int(500 + 40 * slice_mb + 50 * slice_mb / 40)
    assert p.runtime_min("register_single", "a") == 5 + int(50 // 30)


def test_slabs_follow_the_z_factor_and_masks_go_to_their_slab(workdir):
    _photos(workdir / "raw", 23, 1)
    (workdir / "retouch" / "a").mkdir(parents=True)
    p = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 7}, "volume": {"z_factor": 3}})
    names = p.slice_names("a")
    assert len(names) == 23
    # 7 rounded up to 9 (a multiple of z_factor 3): no z block straddles two slabs
    assert p.slab_size("a") == 9 and p.slabs("a") == ["0000", "0001", "0002"]
    assert list(p.slab_positions("a", "0002")) == list(range(18, 23))
    for i in (2, 12):
        write_image(workdir / "retouch" / "a" / f"{names[i]}.png", np.zeros((2, 2, 3), np.uint8))
    write_image(workdir / "retouch" / "a" / "nonsense.png", np.zeros((2, 2, 3), np.uint8))
    got = {s: sorted(Path(f).stem for f in p.slab_mask_inputs("a", "whole", s)) for s in p.slabs("a")}
    # a mask named like no slice goes to every slab, whose job refuses it by name
    assert got == {"0000": sorted([names[2], "nonsense"]), "0001": sorted([names[12], "nonsense"]),
                   "0002": ["nonsense"]}


def test_an_interpolated_key_mask_reaches_exactly_the_slabs_between_it_and_the_next_keys(workdir):
    _photos(workdir / "raw", 30, 1)
    for d in ("retouch/a", "retouch/a_legs"):
        (workdir / d).mkdir(parents=True)
    dissections = {"a": {"legs": {"mask_dir": "retouch/a_legs", "interpolate": True}}}
    p = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 5}, "retouch": {"interpolate": True},
                                                "dissections": dissections})
    names = p.slice_names("a")
    for i in (10, 20):
        write_image(workdir / "retouch" / "a" / f"{names[i]}.png", np.zeros((2, 2, 3), np.uint8))
    write_image(workdir / "retouch" / "a_legs" / f"{names[3]}.png", np.zeros((2, 2, 3), np.uint8))
    write_image(workdir / "retouch" / "a_legs" / f"{names[27]}.png", np.zeros((2, 2, 3), np.uint8))

    def reading(recon, i):
        return [s for s in p.slabs("a") if names[i] in {Path(f).stem for f in p.slab_mask_inputs("a", recon, s)}]

    # slab 0002 (10-14) and 0003 (15-19) lie between the keys; 0004 (20-24) holds key 20 and
    # nothing after it to interpolate; 0001 (5-9) lies before the first key
    assert reading("whole", 10) == ["0002", "0003"]
    assert reading("whole", 20) == ["0002", "0003", "0004"]
    # the dissection's keys 3 and 27 reach every slab of its own recon, not the whole's
    assert reading("legs", 3) == ["0000", "0001", "0002", "0003", "0004", "0005"]
    assert reading("whole", 3) == []
    # interpolate without a mask_dir of its own: refused, naming the dissection and the fix
    with pytest.raises(InputError, match=r"dissections: a: arms: interpolate: true but no mask_dir.*add the mask_dir"):
        _project(workdir, ["a\traw\t40\t40"], {"dissections": {"a": {"arms": {"interpolate": True, "slices": [0, 3]}}}})
    # interpolation off: a mask reaches its own slab only
    q = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 5}})
    assert [s for s in q.slabs("a") if names[20] in {Path(f).stem for f in q.slab_mask_inputs("a", "whole", s)}] \
        == ["0004"]


def test_a_slab_reads_the_masks_of_the_neighbours_it_fills_a_dropped_edge_slice_from(workdir):
    _photos(workdir / "raw", 12, 1)
    (workdir / "retouch" / "a").mkdir(parents=True)
    p = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 4}})
    names = p.slice_names("a")
    for n in names:
        write_image(workdir / "retouch" / "a" / f"{n}.png", np.zeros((2, 2, 3), np.uint8))
    # slices 4 and 5 dropped: slab 0001 (positions 4-7) fills them from slices 3 (slab 0000) and 6;
    # slice 7 dropped: slab 0001 also reads slice 8 (slab 0002)
    (workdir / "config" / "registration").mkdir(parents=True)
    (workdir / "config" / "registration" / "a.tsv").write_text(
        "slice\tdrop\n" + "".join(f"{names[i]}\t1\n" for i in (4, 5, 7)))
    assert p.dropped_slices("a") == frozenset(names[i] for i in (4, 5, 7))
    got = {s: sorted(Path(f).stem for f in p.slab_mask_inputs("a", "whole", s)) for s in p.slabs("a")}
    assert got == {"0000": list(names[0:4]), "0001": list(names[3:9]), "0002": list(names[8:12])}
    # a corrections file registration will refuse: every slab reads every mask (registration names the file)
    q = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 4}})
    (workdir / "config" / "registration" / "a.tsv").write_text("slice\tdrop\nno_such_slice\t1\n")
    assert q.dropped_slices("a") is None
    assert all(len(q.slab_mask_inputs("a", "whole", s)) == 12 for s in q.slabs("a"))


def test_a_volume_slab_waits_only_for_the_registration_slabs_it_reads(workdir):
    _photos(workdir / "raw", 20, 1)
    p = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 4}})
    names = p.slice_names("a")
    # the first (slab 0000) and middle kept slice (position 10: slab 0002) settle the modality
    assert p.modality_slabs("a") == ["0000", "0002"]
    # and in pairs (0000 with 0001, 0002 with 0003; 0004 alone): two one-thread slab jobs at once
    assert {s: p.volume_slab_sources("a", s) for s in p.slabs("a")} == {
        "0000": ["0000", "0001", "0002"], "0001": ["0000", "0001", "0002"], "0002": ["0000", "0002", "0003"],
        "0003": ["0000", "0002", "0003"], "0004": ["0000", "0002", "0004"]}
    # slices 0, 7 and 8 dropped: the first kept is 1, the middle kept (of 17) position 9; slab
    # 0001 fills 7 from 6 and 9 (slab 0002), slab 0002 fills 8 from 6 (slab 0001) and 9
    (workdir / "config" / "registration").mkdir(parents=True)
    (workdir / "config" / "registration" / "a.tsv").write_text(
        "slice\tdrop\n" + "".join(f"{names[i]}\t1\n" for i in (0, 7, 8)))
    q = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 4}})
    assert q.modality_slabs("a") == ["0000", "0002"]
    assert q.volume_slab_sources("a", "0001") == ["0000", "0001", "0002"]
    assert q.volume_slab_sources("a", "0002") == ["0000", "0001", "0002", "0003"]
    assert q.volume_slab_sources("a", "0004") == ["0000", "0002", "0004"]
    # a corrections file registration will refuse: every slab waits for every registration slab
    (workdir / "config" / "registration" / "a.tsv").write_text("slice\tdrop\nno_such_slice\t1\n")
    r = _project(workdir, ["a\traw\t40\t40"], {"scale": {"slab_slices": 4}})
    assert r.volume_slab_sources("a", "0001") == r.slabs("a") == r.modality_slabs("a")


def test_parts_targets_and_render_settings(workdir):
    _photos(workdir / "p", 3, 1)
    _photos(workdir / "c", 3, 2)
    extra = {
        "dissections": {"p": {"head": {"roi": [0, 0, 10, 10]}}},
        "assemblies": {"nodule": {"parts": [{"part": "p/head"}, {"part": "c"}]}},
        "render": {"preset": "publication"},
    }
    p = _project(workdir, ["p\tp\t40\t20", "c\tc\t50\t20"], extra)
    assert p.recons("p") == ["whole", "head"]
    assert p.dissection("p", "head")["name"] == "head"
    parts = p.assembly_parts("nodule")
    assert [(x["name"], x["placement"], x["slice_spacing_um"]) for x in parts] == [
        ("p-head", "identity", 40.0), ("c", "auto", 50.0)]
    assert p.assembly_part_inputs("nodule") == {
        "mesh0": "results/p/mesh/head.ply", "transforms0": "results/p/registered/transforms.tsv",
        "slices0": "results/p/registered/slices", "volume0": "results/p/volume/head.tif",
        "volume_json0": "results/p/volume/head.json", "threshold0": "results/p/threshold/threshold.json",
        "mesh1": "results/c/mesh/whole.ply", "transforms1": "results/c/registered/transforms.tsv",
        "slices1": "results/c/registered/slices", "volume1": "results/c/volume/whole.tif",
        "volume_json1": "results/c/volume/whole.json", "threshold1": "results/c/threshold/threshold.json"}
    targets = p.all_targets()
    assert "results/p/mesh/head_stats.json" in targets
    assert "results/assemblies/nodule/render/xray.mp4" in targets
    assert "results/c/mesh/head_stats.json" not in targets
    x = p.xray_params()
    assert x["resolution"] == [1920, 1080] and x["frames"] == 36 and x["fps"] == 12


def test_assemblies_of_the_same_run_are_refused(workdir):
    _photos(workdir / "p", 3, 1)
    (workdir / "copy").mkdir()
    for f in (workdir / "p").iterdir():
        (workdir / "copy" / f.name).write_bytes(f.read_bytes())
    with pytest.raises(InputError, match="copies of each other"):
        _project(workdir, ["p\tp\t40\t20", "c\tcopy\t40\t20"],
                 {"assemblies": {"n": {"parts": [{"part": "p"}, {"part": "c"}]}}})
    with pytest.raises(InputError, match="listed twice"):
        _project(workdir, ["p\tp\t40\t20"], {"assemblies": {"n": {"parts": [{"part": "p"}, {"part": "p"}]}}})
    with pytest.raises(InputError, match="neither a specimen"):
        _project(workdir, ["p\tp\t40\t20"], {"assemblies": {"n": {"parts": [{"part": "p"}, {"part": "q"}]}}})


def test_small_helpers(tmp_path):
    assert parse_part("a/head") == ("a", "head") and parse_part("a") == ("a", "whole")
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"\0" * 3_000_000)
    b.write_bytes(b"\0" * 1_500_000 + b"\1" + b"\0" * 1_499_999)  # differs only in the middle
    c = tmp_path / "c.bin"
    c.write_bytes(b"\0" * 3_000_001)
    assert fingerprint(a) == fingerprint(b)  # a fingerprint reads the ends only
    assert fingerprint(a) != fingerprint(c)
    m = tmp_path / "masks"
    m.mkdir()
    for name in ("s001.png", ".hidden.png", "s002.tif", "readme.txt"):
        (m / name).write_bytes(b"x")
    assert [Path(x).name for x in list_masks(m)] == ["s001.png", "s002.tif"]
    assert list_masks(tmp_path / "none") == []


def test_a_dissections_colour_is_display_only_and_names_are_checked(workdir):
    _photos(workdir / "p", 3, 1)
    extra = {"dissections": {"p": {"head": {"roi": [0, 0, 10, 10], "colour": "#ff8000"}}}}
    p = _project(workdir, ["p\tp\t40\t20"], extra)
    assert p.dissection("p", "head") == {"roi": [0, 0, 10, 10], "roi_mode": "keep", "interpolate": False,
                                         "name": "head"}
    assert p.turntable_colours("p", "head") == [p.specimen_colours("p")["head"]]
    for bad in ("Objects", "whole_removed", "tail_xray"):
        with pytest.raises(InputError, match="would share file names"):
            _project(workdir, ["p\tp\t40\t20"], {"dissections": {"p": {bad: {"roi": [0, 0, 10, 10]}}}})


def test_tomographic_inputs_list_their_data_and_refuse_masks(workdir):
    vol = box_volume()
    nrrd.write(str(workdir / "ct.nhdr"), vol.transpose(2, 1, 0), {"space directions": np.eye(3) * 0.5,
                                                                  "space": "left-posterior-superior"},
               detached_header=True)
    write_nrrd(workdir / "one.nrrd", vol, (0.5, 0.5, 0.5))
    p = _project(workdir, ["ct\tct.nhdr\t\t", "one\tone.nrrd\t\t"])
    assert set(p.tomo) == {"ct", "one"}
    assert [Path(f).name for f in p.raw_files("ct")] == ["ct.nhdr", "ct.raw.gz"]  # the detached data too
    assert p.raw_files("one") == ("one.nrrd",)
    assert "results/ct/registered/transforms.tsv" not in p.all_targets()
    assert set(p.viewer_page_inputs("ct")) == {"glb", "volume", "volume_json"}
    (workdir / "masks").mkdir()
    (workdir / "masks" / "s001.png").write_bytes(b"x")
    with pytest.raises(InputError, match="masks/ holds retouch masks|masks holds retouch masks"):
        _project(workdir, ["ct\tct.nhdr\t\t"], {"dissections": {"ct": {"part": {"mask_dir": "masks"}}}})


def test_a_dissection_mask_dir_that_does_not_exist_is_refused(workdir):
    _photos(workdir / "raw", 3, 1)
    diss = {"dissections": {"a": {"head": {"mask_dir": "retouch/a/hed"}}}}
    with pytest.raises(InputError, match=r"dissections: a: head: mask_dir 'retouch/a/hed' does not exist "
                                         r"\(the dissection would equal the whole specimen\); create the folder"):
        _project(workdir, ["a\traw\t40\t40"], diss)
    (workdir / "retouch" / "a").mkdir(parents=True)
    (workdir / "retouch" / "a" / "hed").write_text("x")
    with pytest.raises(InputError, match="mask_dir 'retouch/a/hed' is a file, not a folder"):
        _project(workdir, ["a\traw\t40\t40"], diss)
    (workdir / "retouch" / "a" / "hed").unlink()
    (workdir / "retouch" / "a" / "hed").mkdir()  # an empty folder is a dissection still to be painted
    assert _project(workdir, ["a\traw\t40\t40"], diss).mask_inputs("a", "head") == []
    # the volume job refuses it too (a config changed after planning)
    from grindstack.params import check_dissection

    with pytest.raises(InputError, match="mask_dir 'nope' is not a folder"):
        check_dissection({"name": "head", "mask_dir": "nope"}, 3, (30, 50))


@pytest.mark.parametrize(
    ("rows", "extra", "where"),
    [
        (["a\tresults/a/registered/slices\t40\t40"], {}, "specimen 'a': raw_dir 'results/a/registered/slices'"),
        (["a\tresults\t40\t40"], {}, "specimen 'a': raw_dir 'results'"),
        (["a\t./results/../results/simulated/demo/x\t40\t40"], {}, "raw_dir 'results/../results/simulated/demo/x'"),
        (["a\t.snakemake/shadow\t40\t40"], {}, "raw_dir '.snakemake/shadow' lies inside .snakemake/"),
        (["a\traw\t40\t40"], {"retouch": {"dir": "results/retouch"}}, "config: retouch.dir 'results/retouch'"),
        (["a\traw\t40\t40"], {"dissections": {"a": {"head": {"mask_dir": "results/a/qc"}}}},
         "config: dissections: a: head: mask_dir 'results/a/qc'"),
    ],
)
def test_inputs_inside_the_workflow_outputs_are_refused(workdir, rows, extra, where):
    _photos(workdir / "raw", 3, 1)
    _photos(workdir / "results" / "a" / "registered" / "slices", 3, 2)
    (workdir / ".snakemake" / "shadow").mkdir(parents=True)
    (workdir / "results" / "a" / "qc").mkdir()
    with pytest.raises(InputError) as e:
        _project(workdir, rows, extra)
    msg = str(e.value)
    assert where in msg and "lies inside" in msg and "\n" not in msg
    assert "copy those files to a folder outside" in msg


def test_inputs_beside_the_outputs_and_the_simulators_own_are_accepted(workdir):
    _photos(workdir / "results_old" / "raw", 3, 1)  # a name that starts like results/ is not inside it
    p = _project(workdir, ["a\tresults_old/raw\t40\t40", "demo_part\tresults/simulated/demo/part\t40\t40"],
                 {"simulate": {"demo": {"seed": 1, "n_slices": 6, "height": 64, "width": 64,
                                            "pixel_size_um": 40, "slice_spacing_um": 40}}})
    assert p.simulated_source("demo_part") == "demo" and p.raw_files("a")


HOSTILE = 'x"><img src=x onerror=alert(1)><!--<script ><svg onload=alert(2) >_0001.png'


@pytest.mark.parametrize("bad", ["<script>_0002.png", HOSTILE, "mask"])
def test_a_name_with_angle_brackets_is_refused_naming_the_file_and_the_rename(workdir, bad):
    """Snakemake reads `<word>` in an input path as a path variable (UndefinedPathvarException
    when it plans the jobs): the sheet check names the photo (or mask) and the rename."""
    _photos(workdir / "raw", 3, 1)
    if bad == "mask":
        write_image(workdir / "retouch" / "a" / "<s002>.png", np.zeros((30, 50), np.uint8))
        bad, what = "<s002>.png", "retouch mask"
    else:
        (workdir / "raw" / "s003.png").rename(workdir / "raw" / bad)
        what = "photo"
    with pytest.raises(InputError) as e:
        _project(workdir, ["a\traw\t40\t40"])
    msg = str(e.value)
    assert msg.startswith(f"{workdir / 'specimens.tsv'}: specimen 'a': {what} ") and "\n" not in msg
    assert bad in msg
    assert "rename it without '<' and '>'" in msg and repr(bad.replace("<", "").replace(">", "")) in msg


def test_a_dissection_mask_with_angle_brackets_is_refused(workdir):
    """A dissection's masks are Snakemake inputs too (its slab jobs read them)."""
    _photos(workdir / "raw", 3, 1)
    write_image(workdir / "diss" / "<s002>.png", np.zeros((30, 50), np.uint8))
    diss = {"dissections": {"a": {"head": {"mask_dir": "diss"}}}}
    with pytest.raises(InputError, match=r"specimen 'a': retouch mask 'diss/<s002>.png' has '<' or '>'"):
        _project(workdir, ["a\traw\t40\t40"], diss)


def test_a_raw_dir_with_angle_brackets_is_refused(workdir):
    _photos(workdir / "<raw>", 3, 1)
    with pytest.raises(InputError, match=r"specimen 'a': raw_dir '<raw>' has '<' or '>' in its name"):
        _project(workdir, ["a\t<raw>\t40\t40"])


def test_an_assembly_name_with_markup_is_refused(workdir):
    """An assembly's name is a folder of results/assemblies/, a page title and a report
    caption: like specimen ids, letters, digits, '.', '_' and '-' only."""
    for sp in ("a", "b"):
        _photos(workdir / sp, 3, ord(sp))
    parts = {"parts": [{"part": "a"}, {"part": "b"}]}
    with pytest.raises(InputError) as e:
        _project(workdir, ["a\ta\t40\t40", "b\tb\t40\t40"], {"assemblies": {'x"><img src=x>': parts}})
    assert "assemblies" in str(e.value) and "a name of letters, digits, '.', '_' and '-'" in str(e.value)


def test_the_trained_memory_model_takes_the_segment_packages_sizes():
    # planning keeps literals (it must not import the filter bank); they must follow the package
    from grindstack.project import resources
    from grindstack.segment import SHARED_CACHE_PX
    from grindstack.segment.features import SliceFeatures

    f = SliceFeatures(np.zeros((4, 4, 3), np.uint8))
    assert resources.SEG_SHARED_BYTES_PER_PX == 4 * f.n_shared
    assert resources.SEG_SHARED_CACHE_MPX * 1e6 == SHARED_CACHE_PX
