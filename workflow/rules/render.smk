# Blender Cycles turntables (bpy) and mean-intensity "virtual X-ray" videos.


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
        render=render_params(),
        colours=None,
        code=code_digest("render", "io"),
    log:
        f"{RES}/logs/turntable/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/turntable/{{specimen}}/{{recon}}.tsv"
    threads: 2
    resources:
        mem_mb=3000,
        runtime=lambda wc: 10 + config["render"].get("frames", 36) // 6,
    script:
        "../scripts/turntable.py"


rule xray:
    """Mean- (or maximum-) intensity projection video turning like the turntable."""
    input:
        tif=f"{RES}/{{specimen}}/volume/{{recon}}.tif",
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
        frames=config["render"].get("frames", 36),
        fps=config["render"].get("fps", 12),
        mode=config["render"]["xray_mode"],
        axis=config["render"]["axis"],
        elevation_deg=config["render"]["elevation_deg"],
        direction=config["render"]["direction"],
        max_size=max(config["render"].get("resolution") or PRESETS[config["render"]["preset"]]["resolution"]),
        code=code_digest("render", "io"),
    log:
        f"{RES}/logs/xray/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/xray/{{specimen}}/{{recon}}.tsv"
    threads: 2
    resources:
        mem_mb=lambda wc: int(600 + 6 * volume_mb(wc.specimen)),
        runtime=lambda wc: 10 + n_slices(wc.specimen) // 50,
    script:
        "../scripts/xray.py"
