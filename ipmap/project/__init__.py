"""Projects: many environments from one YAML file, built in parallel into one dataset."""

from ipmap.project.build import BuildReport, build_project
from ipmap.project.spec import EnvSpec, Project, load_project
from ipmap.project.tasks import BUILT, EXPORTED, FAILED, UNCHANGED, EnvResult

__all__ = [
    "BUILT",
    "EXPORTED",
    "FAILED",
    "UNCHANGED",
    "BuildReport",
    "EnvResult",
    "EnvSpec",
    "Project",
    "build_project",
    "load_project",
]
