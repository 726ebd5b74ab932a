"""Maps the top-level pipeline folders into the ``mdnex`` namespace.

``converters/``, ``metrics/`` and ``leaderboard/`` install as ``mdnex.converters``,
``mdnex.metrics`` and ``mdnex.leaderboard``, so no generic top-level module lands in
site-packages.
"""

from setuptools import find_packages, setup

ROOTS = {"mdnex": "mdnex", "mdnex.converters": "converters", "mdnex.metrics": "metrics",
         "mdnex.leaderboard": "leaderboard"}

packages, package_dir = [], {}
for name, folder in ROOTS.items():
    package_dir[name] = folder
    packages.append(name)
    packages += [f"{name}.{sub}" for sub in find_packages(folder)]

setup(
    packages=packages,
    package_dir=package_dir,
    package_data={"": ["*.yaml", "*.json", "*.safetensors", "*.txt", "*.md", "*.png"]},
    include_package_data=True,
)
