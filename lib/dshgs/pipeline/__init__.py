"""The pipeline: `pipeline.yaml` (config), stage loading (loader), the artifact store
(store) and the DAG runner (runner)."""
from .config import Pipeline, load_pipeline
from .runner import Plan, Step, execute, plan
from .store import Checkpoint, Store

__all__ = ["Pipeline", "load_pipeline", "Plan", "Step", "plan", "execute", "Store", "Checkpoint"]
