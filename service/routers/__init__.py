"""The service's routes, one router per area; each takes what it works on through the
dependencies of :mod:`service.runtime`.

- :mod:`.localize`: ``POST /localize``, ``POST /localize/batch``
- :mod:`.submaps`: ``GET /submaps/{id}``, ``GET /index``
- :mod:`.health`: ``GET /health``, ``GET /ready``, ``GET /metrics``
- :mod:`.admin`: ``POST /admin/reload`` (included only when an admin key is configured)
"""
