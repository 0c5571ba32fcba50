"""The paper's four VLA families at small scale, on one shared from-scratch backbone (``backbone.py``):
GR00T-style (``gr00t.py``), pi0-style (``pi0.py``), OFT-style (``oft.py``) and DS-VLA-style (``dual.py``).
Each module has ``PRESETS`` (``tiny``: CPU, ``small``: ~10-20M parameters) and ``build(config)``."""
