"""Packaging glue that pyproject.toml cannot say: the source folder `services/` is imported as
`htnlift`, and the gRPC stubs are generated from protos/ at build time (into the wheel, or
into the source tree for an editable install)."""

import importlib.util
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


def _protogen():
    spec = importlib.util.spec_from_file_location("_htnlift_protogen", HERE / "services" / "common" / "protogen.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        if self.editable_mode:
            out = HERE / "services" / "common" / "pb"
        else:
            out = Path(self.build_lib) / "htnlift" / "common" / "pb"
        out.mkdir(parents=True, exist_ok=True)
        _protogen().generate(HERE / "protos", out)


setup(
    package_dir={"htnlift": "services"},
    packages=["htnlift"] + [f"htnlift.{p}" for p in find_packages("services")],
    cmdclass={"build_py": BuildWithStubs},
)
