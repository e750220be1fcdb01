"""Data licences and terms of every supported source dataset (no guessing: an unknown dataset is refused).

A scene carries its dataset's licence string (:func:`license_text`); the export's dataset card and manifest
list each source's licence and terms from :func:`dataset_license`, and the card's ``license`` front matter is
the one licence all sources share, else ``other``.
"""

from __future__ import annotations

from dataclasses import dataclass

from fte_pipeline.sources.base import SourceError


@dataclass(frozen=True)
class DatasetLicense:
    """One dataset's data licence.

    Attributes:
        dataset: the dataset's name as people write it.
        license: licence name.
        hub_id: Hugging Face card licence id ("other" when the licence has none).
        terms: URL of the dataset's terms of use.
        commercial: whether commercial use is permitted.
    """

    dataset: str
    license: str
    hub_id: str
    terms: str
    commercial: bool = False


#: source dataset (``Scene.source``) -> licence.
LICENSES: dict[str, DatasetLicense] = {
    "av2": DatasetLicense("Argoverse 2", "CC BY-NC-SA 4.0", "cc-by-nc-sa-4.0", "https://www.argoverse.org/about.html#terms-of-use"),
    "nuscenes": DatasetLicense("nuScenes", "CC BY-NC-SA 4.0", "cc-by-nc-sa-4.0", "https://www.nuscenes.org/terms-of-use"),
    "nuplan": DatasetLicense("nuPlan", "CC BY-NC-SA 4.0", "cc-by-nc-sa-4.0", "https://www.nuscenes.org/terms-of-use"),
    "navsim": DatasetLicense(
        "NAVSIM / OpenScene (nuPlan)", "CC BY-NC-SA 4.0", "cc-by-nc-sa-4.0", "https://www.nuscenes.org/terms-of-use"
    ),
    "waymo": DatasetLicense(
        "Waymo Open Dataset", "Waymo Dataset License Agreement for Non-Commercial Use", "other", "https://waymo.com/open/terms/"
    ),
}


def dataset_license(dataset: str, origin: str = "", field: str | None = None) -> DatasetLicense:
    """The licence of ``dataset``; raises SourceError naming ``origin`` for a dataset without a known licence."""
    try:
        return LICENSES[dataset]
    except KeyError:
        raise SourceError(
            origin or dataset, f"no licence is known for dataset {dataset!r} (known: {', '.join(sorted(LICENSES))}); "
            "refusing to guess: add it to fte_pipeline/sources/licenses.py", field=field,
        ) from None


def license_text(dataset: str, origin: str = "", field: str | None = None) -> str:
    """``"<licence> (<dataset> terms of use: <url>)"``, the licence string scenes carry."""
    lic = dataset_license(dataset, origin, field)
    return f"{lic.license} ({lic.dataset} terms of use: {lic.terms})"
