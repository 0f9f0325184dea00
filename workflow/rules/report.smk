# The HTML report (`snakemake --report results/report.html`): figures and videos flagged with
# report() in the stage rules, with the captions in workflow/report/.


report: "../report/workflow.rst"
