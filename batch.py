"""Headless batch job: ``blender -b --python-exit-code 1 --python batch.py -- ARGS`` or
``python batch.py ARGS`` with the bpy module. ``--help`` lists the arguments."""
import importlib.util
import sys
from pathlib import Path


def _package():
    """This folder as the package ``scan2cad``, whatever the folder is called and whether
    or not the package is installed, so Blender runs exactly these files."""
    root = Path(__file__).resolve().parent
    loaded = sys.modules.get("scan2cad")
    if loaded is not None and Path(loaded.__file__).resolve().parent == root:
        return loaded
    spec = importlib.util.spec_from_file_location("scan2cad", root / "__init__.py", submodule_search_locations=[str(root)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["scan2cad"] = module
    spec.loader.exec_module(module)
    return module


if __name__ == "__main__":
    _package()
    from scan2cad.blender.batch import main

    sys.exit(main())
