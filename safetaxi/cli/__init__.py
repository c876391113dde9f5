"""The ``safetaxi`` command (:mod:`.main`)."""
