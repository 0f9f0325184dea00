# Blender Cycles turntables (bpy), "virtual X-ray" videos turning the same way, and the two
# side by side.


rule turntable:
    """Cycles turntable of one reconstruction's mesh, a poster still and the .blend scene."""
    input:
        ply=rules.mesh.output.ply,
    output:
        video=report(
            layout.turntable(),
            caption="../report/turntable.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        poster=report(
            layout.poster(),
            caption="../report/poster.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        blend=layout.blend(),
        provenance=layout.provenance(layout.turntable()),
    params:
        render=P.render_params(),
        colours=lambda wc: P.turntable_colours(wc.specimen, wc.recon),  # a dissection in its object colour
        code=code_digest("render", script="turntable"),
    log:
        layout.log("turntable/{specimen}/{recon}"),
    benchmark:
        layout.benchmark("turntable/{specimen}/{recon}")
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
            layout.xray(),
            caption="../report/xray.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        poster=layout.xray_poster(),
        provenance=layout.provenance(layout.xray()),
    params:
        xray=P.xray_params(),
        keep_radius_vox=lambda wc: P.keep_radius_vox(wc.specimen),
        code=code_digest("xray", script="xray"),
    log:
        layout.log("xray/{specimen}/{recon}"),
    benchmark:
        layout.benchmark("xray/{specimen}/{recon}")
    threads: 2
    resources:
        mem_mb=mem_mb("xray"),
        runtime=runtime_min("xray"),
    script:
        "../scripts/xray.py"


rule side_by_side:
    """Turntable | X-ray of one reconstruction in one video, frame for frame (for talks)."""
    input:
        turntable=rules.turntable.output.video,
        xray=rules.xray.output.video,
    output:
        video=report(
            layout.side_by_side(),
            caption="../report/side_by_side.rst",
            category="5 Renders",
            subcategory="{specimen}",
        ),
        provenance=layout.provenance(layout.side_by_side()),
    params:
        fps=config["render"]["fps"],
        code=code_digest("video", script="side_by_side"),
    log:
        layout.log("side_by_side/{specimen}/{recon}"),
    benchmark:
        layout.benchmark("side_by_side/{specimen}/{recon}")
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
            layout.assembly_xray(),
            caption="../report/assembly_xray.rst",
            category="6 Assemblies",
        ),
        poster=layout.assembly_xray_poster(),
        provenance=layout.provenance(layout.assembly_xray()),
    params:
        xray=P.xray_params(),
        part_names=lambda wc: [p["name"] for p in P.assembly_parts(wc.assembly)],
        keep_radius_vox=lambda wc: [P.keep_radius_vox(sp) for _, _, sp, _ in P.assembly_part_specs(wc.assembly)],
        code=code_digest("xray", script="assembly_xray"),
    log:
        layout.log("assembly_xray/{assembly}"),
    benchmark:
        layout.benchmark("assembly_xray/{assembly}")
    threads: 2
    resources:
        mem_mb=mem_mb("assembly_xray", "assembly"),
        runtime=30,
    script:
        "../scripts/assembly_xray.py"


rule assembly_side_by_side:
    """Turntable | X-ray of an assembly in one video, frame for frame (for talks)."""
    input:
        turntable=rules.assembly_turntable.output.video,
        xray=rules.assembly_xray.output.video,
    output:
        video=report(
            layout.assembly_side_by_side(),
            caption="../report/assembly_side_by_side.rst",
            category="6 Assemblies",
        ),
        provenance=layout.provenance(layout.assembly_side_by_side()),
    params:
        fps=config["render"]["fps"],
        code=code_digest("video", script="side_by_side"),
    log:
        layout.log("assembly_side_by_side/{assembly}"),
    benchmark:
        layout.benchmark("assembly_side_by_side/{assembly}")
    threads: 1
    resources:
        mem_mb=800,
        runtime=10,
    script:
        "../scripts/side_by_side.py"
