# The grinding simulator: the built-in demo specimens and the test oracle.


rule simulate:
    """Simulated grinding photos (+ ground truth) for a `simulate:` entry of the config
    (its `scenario` key, passed through with the rest of the entry, picks demo, blockface,
    filled, tube or uneven)."""
    output:
        run=directory(layout.simulated()),
        provenance=layout.provenance(layout.simulated()),
    params:
        cfg=lambda wc: config["simulate"][wc.sim],
        code=code_digest("simulate", script="simulate"),
    log:
        layout.log("simulate/{sim}"),
    benchmark:
        layout.benchmark("simulate/{sim}")
    threads: 1
    resources:
        mem_mb=mem_mb("simulate", "sim"),
        runtime=runtime_min("simulate", "sim"),
    script:
        "../scripts/simulate.py"
