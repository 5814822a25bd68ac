"""Only for the C extensions: every ``imutool/**/_<name>.c`` is built as the module ``imutool.….<_name>``."""

from pathlib import Path

from setuptools import Extension, setup


def extensions():
    for source in sorted(Path("imutool").rglob("_*.c")):
        module = ".".join(source.with_suffix("").parts)
        headers = [str(h) for h in sorted(source.parent.glob("*.h"))]  # shared pieces, e.g. fusion/buffers.h
        yield Extension(module, [str(source)], depends=headers, extra_compile_args=["-O3", "-std=c99"])


setup(ext_modules=list(extensions()))
