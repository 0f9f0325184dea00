# Part and counterpart: two grinding runs of one split nodule merged into one model.


rule assemble:
    """Place the parts of an assembly (manual or automatic placement) and merge them: the
    halves of a split joined at it as one closed surface."""
    input:
        unpack(assembly_part_inputs),
    output:
        glb=layout.merged(),
        ply=layout.merged(fmt="ply"),
        stl=layout.merged(fmt="stl"),
        placement=report(
            layout.placement(),
            caption="../report/assembly.rst",
            category="6 Assemblies",
        ),
        parts=directory(layout.placed_parts()),
        provenance=layout.provenance(layout.placement()),
    params:
        parts=lambda wc: P.assembly_parts(wc.assembly),
        gap_mm=lambda wc: config["assemblies"][wc.assembly]["gap_mm"],
        icp_refine=lambda wc: config["assemblies"][wc.assembly]["icp_refine"],
        mesh=lambda wc: P.assembly_mesh_params(wc.assembly),
        code=code_digest("assemble", script="assemble"),
    log:
        layout.log("assemble/{assembly}"),
    benchmark:
        layout.benchmark("assemble/{assembly}")
    threads: 2
    resources:
        mem_mb=mem_mb("assemble", "assembly"),
        runtime=20,
    script:
        "../scripts/assemble.py"


rule assembly_turntable:
    """Cycles turntable of an assembly, each part in its own colour."""
    input:
        parts=rules.assemble.output.parts,
        placement=rules.assemble.output.placement,
    output:
        video=report(
            layout.assembly_turntable(),
            caption="../report/assembly.rst",
            category="6 Assemblies",
        ),
        poster=layout.assembly_poster(),
        blend=layout.assembly_blend(),
        provenance=layout.provenance(layout.assembly_turntable()),
    params:
        render=P.render_params(),
        code=code_digest("render", script="turntable"),
    log:
        layout.log("assembly_turntable/{assembly}"),
    benchmark:
        layout.benchmark("assembly_turntable/{assembly}")
    threads: 2
    resources:
        mem_mb=3000,
        runtime=30,
    script:
        "../scripts/turntable.py"
