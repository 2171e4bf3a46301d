"""Build hook only; the project's metadata lives in pyproject.toml.

It compiles the C extensions (the per-frame kernels of stages 1-3 and the change-point edge search)
and bundles the data files.

The default config and the paths it names are relative to the project root. A checkout is its own
root, but an installed package has no checkout beside it, so a regular (non-editable) build copies
those files into `efrs_service/_bundled/` with the root's layout; `efrs_service.config.PROJECT_ROOT`
picks that directory when it exists.
"""

from __future__ import annotations

from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
BUNDLE = Path("efrs_service", "_bundled")
FILES = ("config.yaml", "models/efrs_cnn.onnx", "models/efrs_cnn.json", "models/efrs_cnn_int8.onnx",
         "models/efrs_cnn_int8.json", "models/README.md")


def bundled_files() -> list[str]:
    recordings = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "fakes" / "recordings").glob("*.mcap"))
    files = [*FILES, *recordings]
    missing = [name for name in files if not (ROOT / name).is_file()] + ([] if recordings else ["fakes/recordings/*.mcap"])
    if missing:
        # A wheel without them installs fine and only fails at `efrs demo`: stop the build instead.
        raise FileNotFoundError(f"cannot bundle into {BUNDLE}: missing {', '.join(missing)} under {ROOT}")
    return files


class BuildPyWithBundle(build_py):
    def run(self) -> None:
        super().run()
        if self.editable_mode:  # an editable install reads the checkout itself
            return
        for name in bundled_files():
            target = Path(self.build_lib, BUNDLE, name)
            self.mkpath(str(target.parent))
            self.copy_file(str(ROOT / name), str(target), preserve_mode=False)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if self.editable_mode:
            return outputs
        return outputs + [str(Path(self.build_lib, BUNDLE, name)) for name in bundled_files()]

    def get_source_files(self) -> list[str]:
        # sdist collects its file list from here, so a wheel built from an sdist can bundle them too.
        return [*super().get_source_files(), *bundled_files()]


# Per-frame kernels in C, where numpy's passes and call overheads exceed the frame's budget (issues
# 13 and 14); plain C99 and the CPython API, so only a C compiler is needed to build them.
HEADERS = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "efrs_service" / "perception").glob("*.h"))
KERNELS = [
    Extension(f"efrs_service.perception.{name}", sources=[f"efrs_service/perception/{name}.c"],
              depends=HEADERS, extra_compile_args=["-O3", "-std=c99", "-Wall", "-Werror"])
    for name in ("_edges", "_shape", "_sparse_cnn", "_stages", "_stairs")
]

setup(cmdclass={"build_py": BuildPyWithBundle}, ext_modules=KERNELS)
