# The grinding simulator: the built-in demo specimens and the test oracle.


rule simulate:
    """Simulated grinding photos (+ ground truth) for a `simulate:` entry of the config
    (its `scenario` key, passed through with the rest of the entry, picks demo, blockface,
    filled, tube or uneven)."""
    output:
        directory(f"{RES}/simulated/{{sim}}"),
    params:
        cfg=lambda wc: config["simulate"][wc.sim],
        code=code_digest("simulate", "io", "geometry", "render"),  # render: the blockface card's digits
    log:
        f"{RES}/logs/simulate/{{sim}}.log",
    benchmark:
        f"{RES}/benchmarks/simulate/{{sim}}.tsv"
    threads: 1
    resources:
        mem_mb=lambda wc: 600 + int(config["simulate"][wc.sim]["n_slices"] * config["simulate"][wc.sim]["height"] * config["simulate"][wc.sim]["width"] * 2 / 1e6),
        runtime=lambda wc: 5 + config["simulate"][wc.sim]["n_slices"] // 20,
    script:
        "../scripts/simulate.py"
