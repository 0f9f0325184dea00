# Isosurface meshes in millimetres: marching cubes, clean-up, smoothing, decimation, export.


rule mesh:
    """Isosurface of one reconstruction at the specimen's threshold, in mm."""
    input:
        # the OME-Zarr folder, read slab by slab (mesh.mesh_specimen)
        vol=f"{RES}/{{specimen}}/volume/{{recon}}.ome.zarr",
        # the volume's summary: its average-down origin
        volume_json=f"{RES}/{{specimen}}/volume/{{recon}}.json",
        threshold=f"{RES}/{{specimen}}/threshold/threshold.json",
        contact=f"{RES}/{{specimen}}/threshold/contact_sheet.png",
    output:
        ply=f"{RES}/{{specimen}}/mesh/{{recon}}.ply",
        stl=f"{RES}/{{specimen}}/mesh/{{recon}}.stl",
        obj=f"{RES}/{{specimen}}/mesh/{{recon}}.obj",
        glb=f"{RES}/{{specimen}}/mesh/{{recon}}.glb",
        stats=report(
            f"{RES}/{{specimen}}/mesh/{{recon}}_stats.json",
            caption="../report/mesh_stats.rst",
            category="4 Mesh",
            subcategory="{specimen}",
        ),
        timing=f"{RES}/{{specimen}}/mesh/{{recon}}_timing.json",
        removed=f"{RES}/{{specimen}}/mesh/{{recon}}_removed.ply",
        # thumbnails of the pieces the island rule judged (listed in the stats and the QC report)
        pieces=directory(f"{RES}/{{specimen}}/mesh/{{recon}}_pieces"),
        provenance=f"{RES}/{{specimen}}/mesh/{{recon}}.provenance.json",
    params:
        mesh=lambda wc: PARAMS[wc.specimen]["mesh"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: f"{RES}/{wc.specimen}/qc/failed/mesh_{wc.recon}",
        code=code_digest("mesh", script="mesh"),
    log:
        f"{RES}/logs/mesh/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/mesh/{{specimen}}/{{recon}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("mesh"),
        runtime=runtime_min("mesh"),
    script:
        "../scripts/mesh.py"
