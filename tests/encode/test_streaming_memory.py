"""The streaming encode keeps peak RSS independent of H x W (measured in subprocesses)."""

import json
import subprocess
import sys
import textwrap

import pytest

_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, torch
    import unibtf
    from unibtf.btf import Btf
    from unibtf.encode import encode_btf
    from unibtf.model import model_preset
    torch.set_num_threads(1)
    side = int(sys.argv[1])
    from unibtf.process_memory import peak_rss_mib as rss_mb  # not ru_maxrss: inherited
    class Procedural(Btf):
        # values computed on demand: the BTF is never held whole
        def _read_flat(self, flat):
            n = len(self.sampling)
            base = 0.05 + (flat[:, None, None] % 97) / 97.0
            return np.broadcast_to(base + np.arange(n)[None, :, None] * 1e-5,
                                   (len(flat), n, 3)).astype(np.float32)
    s = unibtf.Sampling.rings81()
    codec = unibtf.UniversalCodec(model_preset("cpu", 32)).eval()
    warm = Procedural(16, 16, s)  # two full chunks: the steady state of the loop
    encode_btf(codec, warm, chunk_texels=128)  # allocator and thread pools warm
    before = rss_mb()
    b = Procedural(side, side, s)
    lat = encode_btf(codec, b, chunk_texels=128)
    print(json.dumps({"before": before, "after": rss_mb(), "bytes": b.nbytes,
                      "out_bytes": lat.nbytes, "finite": bool(np.isfinite(lat).all())}))
""")


def _run(tmp_path, side):
    script = tmp_path / "rss_encode.py"
    script.write_text(_SCRIPT)
    out = subprocess.run([sys.executable, str(script), str(side)], check=True,
                         capture_output=True, text=True, timeout=240).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow
def test_streaming_encode_stays_inside_a_memory_budget(tmp_path):
    small, large = _run(tmp_path, 24), _run(tmp_path, 96)
    budget_mb = 96
    assert large["bytes"] > 7 * budget_mb * 2**20  # 725 MB of values, never all in memory
    assert large["finite"] and small["finite"]
    growth_large = large["after"] - large["before"]
    growth_small = small["after"] - small["before"]
    assert growth_large < budget_mb, large
    # independent of H x W: 16x the texels (+680 MB of values) costs no more than the
    # output maps (1.2 MB) plus allocator noise (measured: +-16 MB between identical runs)
    assert growth_large - growth_small < 32, (small, large)
