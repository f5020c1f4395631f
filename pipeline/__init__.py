"""Point cloud -> triangle mesh with local-patch UDF networks (adaptive LoSF-UDF + DCUDF).

Stages live in modules named after them (``io``, ``normalise``, ``queries``,
``curvature``, ``radius``, ``patches``, ``fill``), the network in ``udf/``, the
mesh extractor in ``extract/``, and ``reconstruct`` chains them.
"""

__version__ = "0.1.0"
