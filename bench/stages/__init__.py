"""Benchmark stages: every module here registers its stages with `harness.stage` on import.

To add a stage (bake, capping, palette ...), add a module beside these with

    from harness import Row, stage

    @stage("bake", order=40, title="Bake 50 frames into shape keys")
    def run(ctx) -> list[Row]:
        ...

`ctx` (harness.Context) carries the installed add-on, its engine modules, the
--quick flag, the machine's bandwidth and a cache for sharing built scenes
(see `kernel.shared_tube`). Time vblend and the competitor with
`harness.interleaved` in the same process and return one Row per case.
"""

import importlib
import pkgutil


def load_all() -> None:
    for module in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        importlib.import_module(f"{__name__}.{module.name}")
