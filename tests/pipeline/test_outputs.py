"""pipeline.outputs: the one record of versions (the file helpers are tested with the sweep's outputs)."""

import platform
from importlib.metadata import version

from pipeline.outputs import RECORDED_PACKAGES, package_versions


def test_package_versions_records_python_then_each_package_in_order():
    versions = package_versions()
    assert list(versions) == ["python", *RECORDED_PACKAGES]
    assert versions["python"] == platform.python_version() and versions["numpy"] == version("numpy")


def test_package_versions_of_other_packages_marks_the_absent_ones():
    versions = package_versions(("numpy", "no-such-distribution-xyz"), absent="missing")
    assert versions == {"python": platform.python_version(), "numpy": version("numpy"),
                        "no-such-distribution-xyz": "missing"}
    assert package_versions(("no-such-distribution-xyz",))["no-such-distribution-xyz"] == "not installed"
