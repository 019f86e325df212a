"""ament_python package glyco_guard: one package, several top-level Python packages (the rooms)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "glyco_guard"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench"]),
    package_data={"perfusion_model": ["data/*.csv", "data/*.md", "data/*.txt"],
                  "glyco_guard.testkit": ["clock_offset.c"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.json")),
        (f"share/{PACKAGE}/launch", glob("launch/*_launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="glyco_guard maintainers",
    maintainer_email="maintainers@glyco-guard.org",
    description="Predictive modular constraint handling for glycosylation in perfusion culture",
    license="Apache-2.0 (code); CC-BY-NC-SA-4.0 (perfusion_model/data)",
    extras_require={"test": ["pytest"]},
    entry_points={
        "console_scripts": [
            "glyco-guard = glyco_guard.cli:main",
            "perfusion_sim = perfusion_sim.node:main",
            "plant_gateway = plant_gateway.node:main",
            "controller = controller_node.node:main",
            "safety_filter = safety_filter_node.node:main",
            "margin_adaptor = margin_adaptor_node.node:main",
            "audit_recorder = audit_recorder.node:main",
        ],
    },
)
