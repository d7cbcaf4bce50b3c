import numpy as np

from unibtf.demo import run_demo
from unibtf.formats.container import write_container
from unibtf.latent_io import read_latents


def test_demo_writes_table_sheet_and_latents_and_says_where(tmp_path, two_materials,
                                                            random_codecs):
    src = write_container(tmp_path / "alpha12.h5", two_materials[0])
    lines = []
    r = run_demo(src, tmp_path / "out", codecs=random_codecs, progress=False, log=lines.append)
    assert r.out_dir == (tmp_path / "out").resolve()
    assert "| Universal (32) |" in r.table_text and "| PCA total storage (8) |" in r.table_text
    assert "Custom network" not in r.table_text  # only with with_custom=True
    assert r.comparison_png.read_bytes()[:4] == b"\x89PNG"
    lat, meta = read_latents(r.latent_maps[0])
    assert lat.shape == (12, 10, 32) and np.isfinite(lat).all()
    assert any("encoding" in line for line in lines)
