"""The SAFE-TAXI companion: the program on each aircraft's companion computer
(``python -m companion --config FILE``). It imports the shared layer
(:mod:`safetaxi`) and nothing of the SOC or the harness."""
