# The grinding simulator: the built-in demo specimens and the test oracle.


rule simulate:
    """Simulated grinding photos (+ ground truth) for a `simulate:` entry of the config
    (its `scenario` key, passed through with the rest of the entry, picks demo, blockface,
    filled, tube or uneven)."""
    output:
        run=directory(f"{RES}/simulated/{{sim}}"),
        provenance=f"{RES}/simulated/{{sim}}.provenance.json",
    params:
        cfg=lambda wc: config["simulate"][wc.sim],
        code=code_digest("simulate", script="simulate"),
    log:
        f"{RES}/logs/simulate/{{sim}}.log",
    benchmark:
        f"{RES}/benchmarks/simulate/{{sim}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("simulate", "sim"),
        runtime=runtime_min("simulate", "sim"),
    script:
        "../scripts/simulate.py"
