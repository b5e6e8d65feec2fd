"""SecOC-style authenticated frames: truncated AES-CMAC, freshness values, keys, endpoints.

- :mod:`dbc.secoc.cmac`: the authenticator (AES-CMAC, RFC 4493, ``cryptography``);
- :mod:`dbc.secoc.keys`: the key model, key files, simulation keys;
- :mod:`dbc.secoc.freshness`: freshness values and the epoch store;
- :mod:`dbc.secoc.endpoint`: one party's protect / verify of frames.

The secured layouts are in :mod:`dbc.secoc_layout`; the design is ``docs/secoc.md``.
"""

from dbc.secoc.endpoint import SecocEndpoint
from dbc.secoc.keys import KeyRing

__all__ = ["KeyRing", "SecocEndpoint"]
