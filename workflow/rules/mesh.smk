# Isosurface meshes in millimetres: marching cubes, clean-up, smoothing, decimation, export.


rule mesh:
    """Isosurface of one reconstruction at the specimen's threshold, in mm."""
    input:
        # the OME-Zarr folder, read slab by slab (mesh.mesh_specimen)
        vol=layout.volume(),
        # the volume's summary: its average-down origin
        volume_json=layout.volume_json(),
        threshold=rules.threshold.output.json,
        contact=rules.threshold.output.contact,
    output:
        ply=layout.mesh(),
        stl=layout.mesh(fmt="stl"),
        obj=layout.mesh(fmt="obj"),
        glb=layout.mesh(fmt="glb"),
        stats=report(
            layout.mesh_stats(),
            caption="../report/mesh_stats.rst",
            category="4 Mesh",
            subcategory="{specimen}",
        ),
        timing=layout.mesh_timing(),
        removed=layout.removed_pieces(),
        # thumbnails of the pieces the island rule judged (listed in the stats and the QC report)
        pieces=directory(layout.piece_thumbnails()),
        provenance=layout.provenance(layout.mesh()),
    params:
        mesh=lambda wc: PARAMS[wc.specimen]["mesh"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: layout.qc_failed(wc.specimen, f"mesh_{wc.recon}"),
        code=code_digest("mesh", script="mesh"),
    log:
        layout.log("mesh/{specimen}/{recon}"),
    benchmark:
        layout.benchmark("mesh/{specimen}/{recon}")
    threads: 1
    resources:
        mem_mb=mem_mb("mesh"),
        runtime=runtime_min("mesh"),
    script:
        "../scripts/mesh.py"
