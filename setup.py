"""The one compiled part of pram (metadata is in pyproject.toml): matching by projection's radius
search, pram.localization.radius_search. A C compiler and the Python headers are all it needs."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("pram.localization._radius_search", ["src/pram/localization/_radius_search.c"],
                             extra_compile_args=["-O3"])])
