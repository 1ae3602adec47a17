"""SCoTS core: pure science (numpy + torch + env packages). No HTTP, SQL or Ray in here."""

__version__ = "0.1.0"

import logging as _logging

_logging.getLogger("faiss.loader").setLevel(_logging.WARNING)  # it logs every failed SIMD variant at INFO
