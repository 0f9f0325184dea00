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
        meshes=lambda wc: [f"{RES}/{wc.specimen}/mesh/{r}.ply" for r in P.recons(wc.specimen)],
    output:
        glb=f"{RES}/{{specimen}}/mesh/objects.glb",
        provenance=f"{RES}/{{specimen}}/mesh/objects.provenance.json",
    params:
        recons=lambda wc: P.recons(wc.specimen),
        colours=lambda wc: P.specimen_colours(wc.specimen),
        code=code_digest("viewer", script="viewer"),
    log:
        f"{RES}/logs/objects/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/objects/{{specimen}}.tsv"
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
            f"{RES}/{{specimen}}/viewer.html",
            caption="../report/viewer.rst",
            category="7 Viewer",
            labels={"page": "{specimen}"},
        ),
        provenance=f"{RES}/{{specimen}}/viewer.provenance.json",
    params:
        viewer=config["viewer"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        assets=data_digest("viewer_page", "vendor"),
        code=code_digest("viewer", script="viewer"),
    log:
        f"{RES}/logs/viewer/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/viewer/{{specimen}}.tsv"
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
            f"{RES}/assemblies/{{assembly}}/viewer.html",
            caption="../report/viewer.rst",
            category="7 Viewer",
            labels={"page": "assembly {assembly}"},
        ),
        provenance=f"{RES}/assemblies/{{assembly}}/viewer.provenance.json",
    params:
        viewer=config["viewer"],
        runs=lambda wc: P.assembly_viewer_runs(wc.assembly),
        assets=data_digest("viewer_page", "vendor"),
        code=code_digest("viewer", script="viewer"),
    log:
        f"{RES}/logs/viewer/assembly_{{assembly}}.log",
    benchmark:
        f"{RES}/benchmarks/viewer/assembly_{{assembly}}.tsv"
    threads: 1
    resources:
        mem_mb=2500,
        runtime=15,
    script:
        "../scripts/viewer.py"
