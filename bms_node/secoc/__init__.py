"""SecOC-style authenticated frames: truncated AES-CMAC, freshness values, keys, endpoints.

- :mod:`bms_node.secoc.cmac`: the authenticator (AES-CMAC, RFC 4493, ``cryptography``);
- :mod:`bms_node.secoc.keys`: the key model, key files, simulation keys;
- :mod:`bms_node.secoc.freshness`: freshness values and the epoch store;
- :mod:`bms_node.secoc.endpoint`: one party's protect / verify of frames.

The secured layouts are in :mod:`dbc.secoc_layout`; the design is ``docs/secoc.md``.
"""

from bms_node.secoc.endpoint import SecocEndpoint
from bms_node.secoc.keys import KeyRing

__all__ = ["KeyRing", "SecocEndpoint"]
