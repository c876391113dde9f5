"""``python -m safetaxi.cli``: the ``safetaxi`` command."""
from safetaxi.cli.main import main

main()
