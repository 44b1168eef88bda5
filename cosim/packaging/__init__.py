"""Building the FMUs: pythonfmu's build, our native library swapped in (``fmu_binary``), the
modelDescription made honest (units, dependencies, fixed step), the bundle manifest, and one
cached C compile (``c_compile``). Imports ``cosim.core``."""

from cosim.core.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    "REGISTRY": "fmu_build", "FmuSpec": "fmu_build", "build_all": "fmu_build", "build_fmu": "fmu_build",
    "validate": "fmu_build", "check_dir": "fmu_build", "DEFAULT_FMU_DIR": "fmu_build", "REPO_ROOT": "fmu_build",
    "compile_cached": "c_compile",
})
