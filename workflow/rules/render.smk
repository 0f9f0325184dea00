# Blender Cycles turntables (bpy), "virtual X-ray" videos turning the same way, and the two
# side by side.


rule turntable:
    """Cycles turntable of one reconstruction's mesh, a poster still and the .blend scene."""
    input:
        ply=f"{RES}/{{specimen}}/mesh/{{recon}}.ply",
    output:
        video=report(
            f"{RES}/{{specimen}}/render/{{recon}}_turntable.mp4",
            caption="../report/turntable.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        poster=report(
            f"{RES}/{{specimen}}/render/{{recon}}_poster.png",
            caption="../report/poster.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        blend=f"{RES}/{{specimen}}/render/{{recon}}.blend",
        provenance=f"{RES}/{{specimen}}/render/{{recon}}_turntable.provenance.json",
    params:
        render=P.render_params(),
        colours=lambda wc: P.turntable_colours(wc.specimen, wc.recon),  # a dissection in its object colour
        code=code_digest("render", script="turntable"),
    log:
        f"{RES}/logs/turntable/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/turntable/{{specimen}}/{{recon}}.tsv"
    threads: 2
    resources:
        mem_mb=3000,
        runtime=10 + config["render"]["frames"] // 6,
    script:
        "../scripts/turntable.py"


rule xray:
    """Virtual X-ray turning like the turntable (same frames, angles and size): the fossil
    prepared like the mesh and framed like the turntable (default), or the mean/max of the
    grey volume, framed on the block."""
    input:
        unpack(xray_inputs),  # the volume's OME-Zarr (vol) and JSON; in fossil mode the threshold and mesh
    output:
        video=report(
            f"{RES}/{{specimen}}/render/{{recon}}_xray.mp4",
            caption="../report/xray.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        poster=f"{RES}/{{specimen}}/render/{{recon}}_xray_poster.png",
        provenance=f"{RES}/{{specimen}}/render/{{recon}}_xray.provenance.json",
    params:
        xray=P.xray_params(),
        keep_radius_vox=lambda wc: P.keep_radius_vox(wc.specimen),
        code=code_digest("xray", script="xray"),
    log:
        f"{RES}/logs/xray/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/xray/{{specimen}}/{{recon}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("xray"),
        runtime=runtime_min("xray"),
    script:
        "../scripts/xray.py"


rule side_by_side:
    """Turntable | X-ray of one reconstruction in one video, frame for frame (for talks)."""
    input:
        turntable=f"{RES}/{{specimen}}/render/{{recon}}_turntable.mp4",
        xray=f"{RES}/{{specimen}}/render/{{recon}}_xray.mp4",
    output:
        video=report(
            f"{RES}/{{specimen}}/render/{{recon}}_side_by_side.mp4",
            caption="../report/side_by_side.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        provenance=f"{RES}/{{specimen}}/render/{{recon}}_side_by_side.provenance.json",
    params:
        fps=config["render"]["fps"],
        code=code_digest("video", script="side_by_side"),
    log:
        f"{RES}/logs/side_by_side/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/side_by_side/{{specimen}}/{{recon}}.tsv"
    threads: 1
    resources:
        mem_mb=800,
        runtime=10,
    script:
        "../scripts/side_by_side.py"


rule assembly_xray:
    """Virtual X-ray of an assembly: every part's volume placed as in placement.json,
    projected together, framed and turned like the assembly's turntable."""
    input:
        unpack(assembly_xray_inputs),  # placement, parts, each part's OME-Zarr, JSON (and threshold)
    output:
        video=report(
            f"{RES}/assemblies/{{assembly}}/render/xray.mp4",
            caption="../report/assembly_xray.rst",
            category="6 Assemblies",
        ),
        poster=f"{RES}/assemblies/{{assembly}}/render/xray_poster.png",
        provenance=f"{RES}/assemblies/{{assembly}}/render/xray.provenance.json",
    params:
        xray=P.xray_params(),
        part_names=lambda wc: [p["name"] for p in P.assembly_parts(wc.assembly)],
        keep_radius_vox=lambda wc: [P.keep_radius_vox(sp) for _, _, sp, _ in P.assembly_part_specs(wc.assembly)],
        code=code_digest("xray", script="assembly_xray"),
    log:
        f"{RES}/logs/assembly_xray/{{assembly}}.log",
    benchmark:
        f"{RES}/benchmarks/assembly_xray/{{assembly}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("assembly_xray", "assembly"),
        runtime=30,
    script:
        "../scripts/assembly_xray.py"


rule assembly_side_by_side:
    """Turntable | X-ray of an assembly in one video, frame for frame (for talks)."""
    input:
        turntable=f"{RES}/assemblies/{{assembly}}/render/turntable.mp4",
        xray=f"{RES}/assemblies/{{assembly}}/render/xray.mp4",
    output:
        video=report(
            f"{RES}/assemblies/{{assembly}}/render/side_by_side.mp4",
            caption="../report/assembly_side_by_side.rst",
            category="6 Assemblies",
        ),
        provenance=f"{RES}/assemblies/{{assembly}}/render/side_by_side.provenance.json",
    params:
        fps=config["render"]["fps"],
        code=code_digest("video", script="side_by_side"),
    log:
        f"{RES}/logs/assembly_side_by_side/{{assembly}}.log",
    benchmark:
        f"{RES}/benchmarks/assembly_side_by_side/{{assembly}}.tsv"
    threads: 1
    resources:
        mem_mb=800,
        runtime=10,
    script:
        "../scripts/side_by_side.py"
