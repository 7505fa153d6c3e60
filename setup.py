"""Only what pyproject.toml cannot say: the wheel carries the pipeline itself
(pipeline.yaml and stages/, which live beside lib/ in the checkout) as package data under
dshgs/pipeline_data/, so an installed `dshgs` runs outside the checkout. The CLI uses a
pipeline.yaml in the current folder first, then the checkout's, then this copy."""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


class BuildWithPipeline(build_py):
    def run(self):
        super().run()
        dest = Path(self.build_lib) / "dshgs" / "pipeline_data"
        shutil.rmtree(dest, ignore_errors=True)
        dest.mkdir(parents=True)
        shutil.copy2(ROOT / "pipeline.yaml", dest / "pipeline.yaml")
        shutil.copytree(ROOT / "stages", dest / "stages",
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*"))


setup(cmdclass={"build_py": BuildWithPipeline})
