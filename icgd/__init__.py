"""icgd: scan-position correction for electron ptychography (iCGD), as a service.

This package is the user's face: the Python client (:class:`icgd.Client`) and the ``icgd``
command line. It imports neither the numerical core nor the server.
"""

from icgd.client import Client

__all__ = ["Client"]
