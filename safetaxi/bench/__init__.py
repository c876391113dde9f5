"""The committed benchmarks (``safetaxi bench ...``): figures for ``docs/results.md``.

Tools, like the command line: they may start the programs and the harness and,
for the SOC's instrumented run (:mod:`.soc_probe`), import the SOC in its own process.
"""
