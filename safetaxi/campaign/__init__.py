"""``safetaxi campaign``: randomized scenario families run with every method, and their report."""
