#!/bin/bash
# The figures of docs/applications.md, made with the shipped k = 32 weights
# (src/unibtf/weights/cpu_k32.*). About 5 minutes on 2 busy cores.
set -e
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
U=.venv/bin/unibtf
O=${TMPDIR:-/tmp}/unibtf_app_figs; mkdir -p $O docs/img
.venv/bin/python -c "import numpy as np; from PIL import Image; y, x = np.mgrid[:32, :32]; Image.fromarray(((np.hypot(x - 16, y - 16) < 10) * 255).astype(np.uint8)).save('$O/mask_disc.png')"
( time $U render synth:fabric:12 --compare --tiling 2 --no-progress -o docs/img/fig5_plane_fabric12.png ) 2>&1 | tee $O/render1.txt
( time $U render synth:leather:12 --shape cylinder --compare --tiling 2 1 --no-progress -o docs/img/fig5_cylinder_leather12.png ) 2>&1 | tee $O/render2.txt
( time $U render synth:wallpaper:12 --animate 8 --width 128 --height 128 --tiling 2 --no-progress -o $O/anim.gif ) 2>&1 | tee $O/anim.txt
( time $U mipmap synth:fabric:12 -o $O/mip ) 2>&1 | tee $O/mip.txt
cp $O/mip/fig9.png docs/img/fig9_fabric12.png; cp $O/mip/mip_errors.json docs/img/fig9_fabric12.json
( time $U synthesize synth:stone:12 --factor 5 --pixels 256 -o $O/quilt ) 2>&1 | tee $O/quilt.txt
cp $O/quilt/fig10.png docs/img/fig10_stone12.png
( time $U tsne synth:wood:12 synth:wallpaper:12 synth:stone:12 synth:leather:12 synth:felt:12 synth:carpet:12 synth:fabric:12 --per-material 250 -o docs/img/fig1_tsne.png ) 2>&1 | tee $O/tsne.txt
( time $U blend synth:wood:12 synth:fabric:12 --strip 5 --width 160 --height 160 -o docs/img/blend_wood12_fabric12.png ) 2>&1 | tee $O/blend.txt
( time $U blend synth:wood:12 synth:fabric:12 --mask $O/mask_disc.png --tiling 1 --width 192 --height 192 -o docs/img/blend_mask_wood12_fabric12.png ) 2>&1 | tee $O/blendmask.txt
ls -la docs/img
cat $O/mip.txt $O/tsne.txt $O/render1.txt $O/render2.txt
.venv/bin/pytest tests/latent/test_mipmap.py -k fig9 -q
