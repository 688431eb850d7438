"""The production-install smoke tests that ``.ci/smoke_install.py`` runs, one module a part.

``common``: what both recipes share to run things (install steps, the processes they start and
stop, a clean environment); ``http_checks``: what they ask of the running service (``/readyz``,
``POST /v1/detect`` of examples/part.ply, ``/docs``); ``readme`` and ``dockerfile``: the two
recipes. Standard library only: it runs before anything of the project is installed.
"""
