"""Novel views of a finished run: the hybrid scene read back from the store (`scene.py`),
camera paths (`paths.py`) and the `dshgs render` video (`video.py`)."""
