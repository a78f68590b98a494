"""Bundled data: three LGPL-2.1 vessel meshes from SOFA BeamAdapter (see data/README.md)."""

from pathlib import Path

MESH_DIR = Path(__file__).parent / "meshes"
