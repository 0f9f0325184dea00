# The self-contained 3D viewer pages: every reconstruction of a specimen as a coloured
# object (objects.glb), and one viewer.html per specimen and assembly (three.js inlined:
# opens from disk, can be e-mailed). `snakemake viewer` refreshes meshes and pages without
# rendering turntables: the fast look-again loop after a mask edit.


rule viewer:
    """Every viewer page (and the meshes they show), no renders."""
    input:
        P.viewer_targets(),


rule objects:
    """All reconstructions of a specimen as named, coloured objects in one glTF (mm, the
    PLYs' frame)."""
    input:
        meshes=lambda wc: [layout.mesh(wc.specimen, r) for r in P.recons(wc.specimen)],
    output:
        glb=layout.objects(),
        provenance=layout.provenance(layout.objects()),
    params:
        recons=lambda wc: P.recons(wc.specimen),
        colours=lambda wc: P.specimen_colours(wc.specimen),
        code=code_digest("viewer", script="viewer"),
    log:
        layout.log("objects/{specimen}"),
    benchmark:
        layout.benchmark("objects/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("objects"),
        runtime=10,
    script:
        "../scripts/viewer.py"


rule viewer_page:
    """A specimen's self-contained 3D viewer: objects, grinding plane with the slice photos,
    measurements."""
    input:
        unpack(lambda wc: P.viewer_page_inputs(wc.specimen)),
    output:
        html=report(
            layout.viewer_page(),
            caption="../report/viewer.rst",
            category="7 Viewer",
            labels={"page": "{specimen}"},
        ),
        provenance=layout.provenance(layout.viewer_page()),
    params:
        viewer=config["viewer"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        assets=data_digest("viewer_page", "vendor"),
        code=code_digest("viewer", script="viewer"),
    log:
        layout.log("viewer/{specimen}"),
    benchmark:
        layout.benchmark("viewer/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("viewer_page"),
        runtime=runtime_min("viewer_page"),
    script:
        "../scripts/viewer.py"


rule assembly_viewer_page:
    """An assembly's viewer: one object per part, every part's slice photos placed with it."""
    input:
        unpack(lambda wc: P.assembly_viewer_inputs(wc.assembly)),
    output:
        html=report(
            layout.assembly_viewer_page(),
            caption="../report/viewer.rst",
            category="7 Viewer",
            labels={"page": "assembly {assembly}"},
        ),
        provenance=layout.provenance(layout.assembly_viewer_page()),
    params:
        viewer=config["viewer"],
        runs=lambda wc: P.assembly_viewer_runs(wc.assembly),
        assets=data_digest("viewer_page", "vendor"),
        code=code_digest("viewer", script="viewer"),
    log:
        layout.log("viewer/assembly_{assembly}"),
    benchmark:
        layout.benchmark("viewer/assembly_{assembly}")
    threads: 1
    resources:
        mem_mb=2500,
        runtime=15,
    script:
        "../scripts/viewer.py"
