"""Build tiny Sentinel-2 SAFE products (folder or zip) for the tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from rasterio.transform import from_origin

from tests.conftest import FAKE_ORIGIN, write_tif

_OFFSETS = "".join(f'<{{tag}} band_id="{i}">{{offset}}</{{tag}}>' for i in range(13))


def _mtd(level: str, baseline: str, offset: int | None, date: str) -> str:
    if level == "L1C":
        root, quant = (
            "Level-1C_User_Product",
            '<QUANTIFICATION_VALUE unit="none">10000</QUANTIFICATION_VALUE>',
        )
        offsets = (
            f"<Radiometric_Offset_List>{_OFFSETS.format(tag='RADIO_ADD_OFFSET', offset=offset)}</Radiometric_Offset_List>"
            if offset is not None
            else ""
        )
    else:
        root = "Level-2A_User_Product"
        quant = (
            "<QUANTIFICATION_VALUES_LIST>"
            '<BOA_QUANTIFICATION_VALUE unit="none">10000</BOA_QUANTIFICATION_VALUE>'
            '<AOT_QUANTIFICATION_VALUE unit="none">1000.0</AOT_QUANTIFICATION_VALUE>'
            "</QUANTIFICATION_VALUES_LIST>"
        )
        offsets = (
            f"<BOA_ADD_OFFSET_VALUES_LIST>{_OFFSETS.format(tag='BOA_ADD_OFFSET', offset=offset)}</BOA_ADD_OFFSET_VALUES_LIST>"
            if offset is not None
            else ""
        )
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<n1:{root} xmlns:n1="https://psd-14.sentinel2.eo.esa.int/PSD/User_Product_{level}.xsd">
 <n1:General_Info><Product_Info>
  <PRODUCT_START_TIME>{date}T10:15:59.024Z</PRODUCT_START_TIME>
  <PROCESSING_BASELINE>{baseline}</PROCESSING_BASELINE>
  <PRODUCT_TYPE>S2MSI{level[1:]}</PRODUCT_TYPE>
 </Product_Info>
 <Product_Image_Characteristics>{quant}{offsets}</Product_Image_Characteristics>
 </n1:General_Info>
 <n1:Quality_Indicators_Info><Cloud_Coverage_Assessment>12.5</Cloud_Coverage_Assessment></n1:Quality_Indicators_Info>
</n1:{root}>
"""


def make_safe(
    where: Path,
    dn: np.ndarray,
    *,
    level: str = "L1C",
    baseline: str = "05.09",
    offset: int | None = -1000,
    date: str = "2023-06-15",
    zipped: bool = False,
    clouds: np.ndarray | None = None,
) -> Path:
    """A SAFE holding only what the generator needs: MTD XML and the 10 m B02/B03/B04 as JP2,
    and with ``clouds`` (a boolean mask of the 10 m grid, its sides even) the product's cloud
    layer: L2A's SCL at 20 m (class 9, high-probability cloud, where cloudy; 4, vegetation,
    elsewhere), L1C's MSK_CLASSI_B00 at 20 m here (its first band, opaque clouds)."""
    name = f"S2B_MSI{level}_{date.replace('-', '')}T101559_N{baseline.replace('.', '')}_R065_T32TPP_20230615T122312"
    safe = where / f"{name}.SAFE"
    tag = "L1C" if level == "L1C" else "L2A"
    img = safe / "GRANULE" / f"{tag}_T32TPP_A032000_20230615T101559" / "IMG_DATA"
    if level != "L1C":
        img = img / "R10m"
    img.mkdir(parents=True)
    (safe / f"MTD_MSI{level}.xml").write_text(_mtd(level, baseline, offset, date))
    suffix = "_10m.jp2" if level != "L1C" else ".jp2"
    for band, arr in zip(("B04", "B03", "B02"), dn, strict=True):
        write_tif(
            img / f"T32TPP_20230615T101559_{band}{suffix}",
            arr,
            driver="JP2OpenJPEG",
            transform=from_origin(*FAKE_ORIGIN, 10.0, 10.0),
            QUALITY=100,
            REVERSIBLE="YES",
        )
    if clouds is not None:
        small = clouds.reshape(clouds.shape[0] // 2, 2, clouds.shape[1] // 2, 2).any(axis=(1, 3))
        if level != "L1C":
            scl = np.where(small, 9, 4).astype(np.uint8)
            r20 = img.parent / "R20m"
            r20.mkdir()
            path, layer = r20 / "T32TPP_20230615T101559_SCL_20m.jp2", scl[None]
        else:
            qi = img.parent / "QI_DATA"
            qi.mkdir()
            layer = np.stack([small, np.zeros_like(small), np.zeros_like(small)]).astype(np.uint8)
            path = qi / "MSK_CLASSI_B00.jp2"
        write_tif(
            path, layer, driver="JP2OpenJPEG", transform=from_origin(*FAKE_ORIGIN, 20.0, 20.0),
            QUALITY=100, REVERSIBLE="YES",
        )  # fmt: skip
    if not zipped:
        return safe
    archive = shutil.make_archive(str(where / name), "zip", root_dir=where, base_dir=safe.name)
    shutil.rmtree(safe)
    return Path(archive)
