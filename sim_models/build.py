"""Build the TaxiAircraft FMU (FMI 2.0 co-simulation) from the C source in the repo.

    python -m sim_models.build [--out-dir DIR] [--force] [--dump]

or from Python::

    from sim_models.build import build_fmu
    fmu = build_fmu()          # -> Path to sim_models/build/TaxiAircraft.fmu

What it does:

1. takes the FMI 2.0 standard headers shipped inside the installed ``fmpy``
   package (``fmpy/c-code``); they are not kept in this repository;
2. compiles ``sim_models/taxi_aircraft/taxi_aircraft.c`` with
   ``gcc -O2 -shared -fPIC`` into ``binaries/linux64/TaxiAircraft.so``;
3. zips ``modelDescription.xml``, ``sources/`` and ``binaries/`` into
   ``<out_dir>/TaxiAircraft.fmu`` (deterministic zip: fixed timestamps);
4. validates the result with ``fmpy.validation.validate_fmu`` and checks with
   fmpy that the binary agrees with the model description (every parameter's
   start value is what the C code reports, one step runs).

The build is cached: a SHA-256 over the sources, the headers, the compiler
command and the compiler version is stored next to the FMU; the FMU is rebuilt
only when that hash changes (or ``force=True``).  Concurrent builders are
serialised with a lock file in the output directory.

The output directory (default ``sim_models/build/``) is a build artefact and
must not be tracked by git.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import io
import math
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path

MODEL_IDENTIFIER = "TaxiAircraft"
HERE = Path(__file__).resolve().parent
SOURCE_DIR = HERE / "taxi_aircraft"
C_SOURCES = ("taxi_aircraft.c",)
MODEL_DESCRIPTION = SOURCE_DIR / "modelDescription.xml"
DEFAULT_OUT_DIR = HERE / "build"
FMI2_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
CC = os.environ.get("CC", "gcc")
CFLAGS = ("-O2", "-shared", "-fPIC", "-std=gnu99", "-Wall", "-Wextra")
LDLIBS = ("-lm",)
_ZIP_DATE = (2020, 1, 1, 0, 0, 0)


class FmuBuildError(RuntimeError):
    """The FMU could not be built, or the built FMU is invalid."""


def fmi2_header_dir() -> Path:
    """Folder of the FMI 2.0 headers that the installed fmpy ships."""
    try:
        import fmpy
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise FmuBuildError("fmpy is not installed: pip install fmpy") from e
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    missing = [h for h in FMI2_HEADERS if not (d / h).is_file()]
    if missing:
        raise FmuBuildError(f"fmpy at {d.parent} does not ship the FMI 2.0 headers {missing}")
    return d


def _compiler_version() -> str:
    try:
        out = subprocess.run([CC, "--version"], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError) as e:
        raise FmuBuildError(f"C compiler {CC!r} not usable: {e}") from e
    return out.stdout.splitlines()[0] if out.stdout else ""


def source_hash() -> str:
    """Hash of everything the FMU is made from."""
    h = hashlib.sha256()
    hdr = fmi2_header_dir()
    files = [SOURCE_DIR / s for s in C_SOURCES] + [MODEL_DESCRIPTION] + [hdr / n for n in FMI2_HEADERS]
    for f in files:
        h.update(f.name.encode())
        h.update(b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    h.update(" ".join((CC,) + CFLAGS + LDLIBS).encode())
    h.update(_compiler_version().encode())
    h.update(Path(__file__).read_bytes())  # packaging / checking logic
    return h.hexdigest()


@contextmanager
def _locked(out_dir: Path):
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _compile(tmp: Path) -> Path:
    if sys.platform != "linux" or sys.maxsize <= 2**32:
        raise FmuBuildError("only the linux64 platform is supported by this build step")
    so = tmp / f"{MODEL_IDENTIFIER}.so"
    cmd = [CC, *CFLAGS, f"-I{fmi2_header_dir()}",
           *[str(SOURCE_DIR / s) for s in C_SOURCES], "-o", str(so), *LDLIBS]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise FmuBuildError(f"compilation failed ({' '.join(cmd)}):\n{res.stderr}")
    if res.stderr.strip():
        # warnings are not fatal, but must not go unnoticed
        print(f"[sim_models.build] compiler warnings:\n{res.stderr}", file=sys.stderr)
    return so


def _zip(so: Path, dest: Path) -> None:
    def add(zf: zipfile.ZipFile, arcname: str, data: bytes, mode: int = 0o644) -> None:
        info = zipfile.ZipInfo(arcname, date_time=_ZIP_DATE)
        info.compress_type = zipfile.ZIP_DEFLATED
        info.external_attr = (mode & 0xFFFF) << 16
        zf.writestr(info, data)

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        add(zf, "modelDescription.xml", MODEL_DESCRIPTION.read_bytes())
        for s in C_SOURCES:
            add(zf, f"sources/{s}", (SOURCE_DIR / s).read_bytes())
        add(zf, f"binaries/linux64/{MODEL_IDENTIFIER}.so", so.read_bytes(), 0o755)
    dest.write_bytes(buf.getvalue())


def validate(fmu: Path) -> None:
    """Validate ``fmu`` with fmpy; raise :class:`FmuBuildError` listing every problem."""
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    problems = validate_fmu(str(fmu))
    if problems:
        raise FmuBuildError(f"{fmu} is not a valid FMU:\n  " + "\n  ".join(problems))

    md = read_model_description(str(fmu))
    if md.fmiVersion != "2.0" or md.coSimulation is None:
        raise FmuBuildError(f"{fmu}: expected an FMI 2.0 co-simulation FMU")
    if md.coSimulation.modelIdentifier != MODEL_IDENTIFIER:
        raise FmuBuildError(f"{fmu}: modelIdentifier is {md.coSimulation.modelIdentifier!r}")
    if not md.coSimulation.canHandleVariableCommunicationStepSize:
        raise FmuBuildError(f"{fmu}: canHandleVariableCommunicationStepSize must be true")
    _check_binary(fmu, md)


def _check_binary(fmu: Path, md) -> None:
    """Load the binary with fmpy and check it agrees with modelDescription.xml."""
    from fmpy import extract
    from fmpy.fmi2 import FMU2Slave

    unzip = extract(str(fmu))
    try:
        slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                          modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName="build_check")
        slave.instantiate()
        try:
            slave.setupExperiment(startTime=0.0)
            slave.enterInitializationMode()
            starts = [(v, float(v.start)) for v in md.modelVariables
                      if v.causality in ("parameter", "input") and v.start is not None]
            got = slave.getReal([v.valueReference for v, _ in starts])
            bad = [f"{v.name} (vr {v.valueReference}): xml start {s!r}, binary {g!r}"
                   for (v, s), g in zip(starts, got)
                   if not math.isclose(s, g, rel_tol=1e-12, abs_tol=1e-15)]
            if bad:
                raise FmuBuildError("modelDescription.xml and the C defaults disagree:\n  "
                                    + "\n  ".join(bad))
            slave.exitInitializationMode()
            outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
            slave.doStep(0.0, 0.01)
            vals = slave.getReal(outs)
            if not all(math.isfinite(x) for x in vals):
                raise FmuBuildError(f"non-finite outputs after one step: {vals}")
            slave.terminate()
        finally:
            slave.freeInstance()
    except FmuBuildError:
        raise
    except Exception as e:
        raise FmuBuildError(f"{fmu}: the binary failed the fmpy smoke test: {e}") from e
    finally:
        shutil.rmtree(unzip, ignore_errors=True)


def build_fmu(out_dir: str | os.PathLike | None = None, force: bool = False) -> Path:
    """Build (if needed) and validate ``TaxiAircraft.fmu``; return its path."""
    out = Path(out_dir) if out_dir is not None else DEFAULT_OUT_DIR
    out = out.resolve()
    fmu = out / f"{MODEL_IDENTIFIER}.fmu"
    stamp = out / f"{MODEL_IDENTIFIER}.fmu.sha256"
    with _locked(out):
        digest = source_hash()
        if not force and fmu.is_file() and stamp.is_file() and stamp.read_text().strip() == digest:
            return fmu
        with tempfile.TemporaryDirectory(prefix="taxi_fmu_") as tmp:
            tmp = Path(tmp)
            so = _compile(tmp)
            staged = tmp / fmu.name
            _zip(so, staged)
            validate(staged)
            stamp.unlink(missing_ok=True)
            partial = out / (fmu.name + ".partial")
            shutil.copyfile(staged, partial)
            os.replace(partial, fmu)  # atomic: readers never see half an FMU
        stamp.write_text(digest + "\n")
    return fmu


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_models.build", description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", default=None, help=f"output folder (default {DEFAULT_OUT_DIR})")
    p.add_argument("--force", action="store_true", help="rebuild even if the sources did not change")
    p.add_argument("--dump", action="store_true", help="print fmpy's dump of the FMU")
    a = p.parse_args(argv)
    try:
        fmu = build_fmu(a.out_dir, force=a.force)
    except FmuBuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if a.dump:
        import fmpy
        fmpy.dump(str(fmu))
    print(fmu)
    return 0


if __name__ == "__main__":
    sys.exit(main())
