"""Novel views of a finished run: the hybrid scene read back from the store (`hybrid_scene.py`),
camera paths (`paths.py`) and the `dshgs render` video along one (`render_path.py`)."""
