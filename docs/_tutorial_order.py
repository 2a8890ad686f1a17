"""The tutorials' order in the gallery: as a learner reads them, the order tutorials/README.rst lists them in."""
import re
from pathlib import Path

TUTORIALS = re.findall(r":doc:`([a-z_]+)`", (Path(__file__).parents[1] / "tutorials" / "README.rst").read_text())


class ReadmeOrder:
    """sphinx-gallery's ``within_subsection_order``: a file's place in :data:`TUTORIALS`."""

    def __init__(self, src_dir: str) -> None:
        self.src_dir = src_dir

    def __call__(self, filename: str) -> int:
        return TUTORIALS.index(Path(filename).stem)

    def __repr__(self) -> str:  # sphinx-gallery compares the config by repr
        return f"<{type(self).__name__}>"
