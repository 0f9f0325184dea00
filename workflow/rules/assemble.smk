# Part and counterpart: two grinding runs of one split nodule merged into one model.


rule assemble:
    """Place the parts of an assembly (manual or automatic placement) and merge them: the
    halves of a split joined at it as one closed surface."""
    input:
        unpack(assembly_part_inputs),
    output:
        glb=f"{RES}/assemblies/{{assembly}}/merged.glb",
        ply=f"{RES}/assemblies/{{assembly}}/merged.ply",
        stl=f"{RES}/assemblies/{{assembly}}/merged.stl",
        placement=report(
            f"{RES}/assemblies/{{assembly}}/placement.json",
            caption="../report/assembly.rst",
            category="6 Assemblies",
        ),
        parts=directory(f"{RES}/assemblies/{{assembly}}/parts"),
        provenance=f"{RES}/assemblies/{{assembly}}/placement.provenance.json",
    params:
        parts=lambda wc: P.assembly_parts(wc.assembly),
        gap_mm=lambda wc: config["assemblies"][wc.assembly]["gap_mm"],
        icp_refine=lambda wc: config["assemblies"][wc.assembly]["icp_refine"],
        mesh=lambda wc: P.assembly_mesh_params(wc.assembly),
        code=code_digest("assemble", script="assemble"),
    log:
        f"{RES}/logs/assemble/{{assembly}}.log",
    benchmark:
        f"{RES}/benchmarks/assemble/{{assembly}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("assemble", "assembly"),
        runtime=20,
    script:
        "../scripts/assemble.py"


rule assembly_turntable:
    """Cycles turntable of an assembly, each part in its own colour."""
    input:
        parts=f"{RES}/assemblies/{{assembly}}/parts",
        placement=f"{RES}/assemblies/{{assembly}}/placement.json",
    output:
        video=report(
            f"{RES}/assemblies/{{assembly}}/render/turntable.mp4",
            caption="../report/assembly.rst",
            category="6 Assemblies",
        ),
        poster=f"{RES}/assemblies/{{assembly}}/render/poster.png",
        blend=f"{RES}/assemblies/{{assembly}}/render/assembly.blend",
        provenance=f"{RES}/assemblies/{{assembly}}/render/turntable.provenance.json",
    params:
        render=P.render_params(),
        code=code_digest("render", script="turntable"),
    log:
        f"{RES}/logs/assembly_turntable/{{assembly}}.log",
    benchmark:
        f"{RES}/benchmarks/assembly_turntable/{{assembly}}.tsv"
    threads: 2
    resources:
        mem_mb=3000,
        runtime=30,
    script:
        "../scripts/turntable.py"
