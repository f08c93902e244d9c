"""st3d_plugin: LiDAR Distillation (Wei et al., ECCV 2022) as a plugin for ST3D-style UDA."""
from setuptools import find_packages, setup

# The built-in configs/ and patches/ stay at the repository root; a non-editable install ships them
# inside the package as st3d_plugin/_data/configs and st3d_plugin/_data/patches, which
# st3d_plugin/resources.py finds (an editable install and a checkout use the root folders).
DATA = {"st3d_plugin._data.configs": "configs", "st3d_plugin._data.patches": "patches"}

setup(
    name="st3d_plugin",
    version="0.1.0",
    description="LiDAR Distillation pretraining for ST3D-style unsupervised domain adaptation "
    "of LiDAR 3-D detectors, from high-beam to low-beam sensors",
    packages=find_packages(include=["st3d_plugin", "st3d_plugin.*"]) + list(DATA),
    package_dir=DATA,
    package_data={name: ["**/*.yaml", "**/*.md"] for name in DATA},
    python_requires=">=3.9",
    # torch is pinned by the Makefile (CPU wheel); GPU users install their own build first.
    install_requires=[
        "torch>=1.13",  # torch.load(weights_only=True); numpy values in checkpoints need 2.5
        "numpy>=1.23",
        "scikit-learn>=1.2",
        "scipy>=1.9",  # Hungarian matching of ST3D's bipartite ensemble (comes with scikit-learn)
        "threadpoolctl>=3.1",  # one BLAS thread per data-loader worker (comes with scikit-learn)
        "pyyaml>=6.0",
        "easydict>=1.10",
        "tensorboard>=2.12",
        "tqdm>=4.60",
        "matplotlib>=3.6",
    ],
    extras_require={
        "test": ["pytest>=7", "pytest-timeout>=2"],
        # ST3D's own tools on a machine without CUDA (`st3d-ld patch --cpu`, `st3d-ld smoke`):
        # spconv 2's CPU build, numba for ST3D's KITTI evaluation, and what ST3D itself imports
        "st3d-cpu": ["spconv==2.3.8", "numba>=0.57", "tensorboardX>=2.6", "scikit-image>=0.19"],
    },
    entry_points={"console_scripts": ["st3d-ld=st3d_plugin.cli.main:main"]},
)
