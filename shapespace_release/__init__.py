"""Release artifacts in one command: ``python -m shapespace_release --out dist/``.

Run from a checkout (this package is not in the wheel). Builds, into a staging
folder first and into ``--out`` only when every part succeeded:

* ``python``: the wheel and the sdist (``python -m build``; the wheel must stay under 5 MB);
* ``blender``: the Blender extension zips, one per platform (``blender_addon/build.py``);
* ``blender-models``: the same zips with the default models inside (``build.py --models-from``);
* ``meshlab``: the MeshLab plugin archives, one per precision (``shapespace_meshlab.package``);

then ``SHA256SUMS`` over what it wrote, in the format ``sha256sum -c`` reads.

Modules: :mod:`.parts` (one builder per part), :mod:`.checksums` (SHA256SUMS),
``__main__`` (the command line).
"""
