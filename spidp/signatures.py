"""The plugin API for call signatures (stable path): ``Signature``, ``Slot``, ``REQUIRED``.
The implementation lives in ``spidp.params.signatures``."""
from spidp.params.signatures import REQUIRED, Signature, SignatureTable, Slot, default_table  # noqa: F401

__all__ = ["REQUIRED", "Signature", "SignatureTable", "Slot", "default_table"]
