"""Only for the C extensions: every ``imutool/**/_<name>.c`` is built as the module ``imutool.….<_name>``."""

from pathlib import Path

from setuptools import Extension, setup


def extensions():
    for source in sorted(Path("imutool").rglob("_*.c")):
        module = ".".join(source.with_suffix("").parts)
        yield Extension(module, [str(source)], extra_compile_args=["-O3", "-std=c99"])


setup(ext_modules=list(extensions()))
