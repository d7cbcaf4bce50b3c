#!/bin/bash
# README Table 1 and the held-out tables of docs/accuracy.md, with the shipped weights
# (src/unibtf/weights/). Needs the databases of docs/synth.md:
#   unibtf make-database data/db --preview                              (Table 1's materials)
#   make database-full (or its first parts)                             (data/world: Dome 1 renders)
#   unibtf make-database data/pt --classes wood wallpaper stone leather felt carpet fabric \
#       --indices 12 --source mitsuba --sampling rings81                (path-traced held-out)
# Every table is measured in Table 1's fixed metric space (--metric table1). With
# CUSTOM=--custom the first command also trains the custom network of [RJGW19] on each
# material until converged (up to 10,000 steps; measured 2026-12-18: 5,000-8,250 steps,
# 7-14 minutes per material on one shared AVX2 core, 67 minutes for the 7; 2026-12-25 on
# AVX-512: 4,750-7,000 steps, 45 minutes for the 7, mean 293 against 270); its fits are
# cached in $O/db/custom_cache, so a rerun with new weights does not retrain them.
# Measured 2026-12-25 (session 13, AVX-512), one shared core each: 267 s, 407 s and 149 s for
# the first three commands (the custom network's fits cached), 4 processes on 2 cores;
# session 17 (AVX-512, with --adapt-layers 1 2): 1,367 s, 1,393 s and 215 s, the first
# and third in one lane, the second in another, 1-2 more jobs on the machine.
set -e
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
U=.venv/bin/unibtf
O=${1:-eval}
mkdir -p "$O"
# Table 1: the 7 procedural held-out materials at rings81, every shipped k, Fig. 7, and
# the shipped k = 128 and 256 adapted to each material (encode --adapt) at 16, 32 and 64,
# the adapted output layer reading the last hidden layer and the last two (--adapt-layers)
$U evaluate --db data/db -o "$O/db" --metric table1 --threads 1 ${CUSTOM:---no-custom} \
    --adapt 16 32 64 --adapt-from 128 256 --adapt-layers 1 2
# the same materials rendered at Bonn Dome 1 (22,801 pairs): k = 32 against PCA at 22 components
$U evaluate data/world/{wood,wallpaper,stone,leather,felt,carpet,fabric}12-ubo2014.h5 \
    -o "$O/dome1" --metric table1 --threads 1 --latent-sizes 32 128 256 --no-custom \
    --fig7-texels 64 --adapt 32 --adapt-from 128 256 --adapt-layers 1 2
# the path-traced held-out materials (Mitsuba 3, rings81)
$U evaluate data/pt/{wood,wallpaper,stone,leather,felt,carpet,fabric}12-mitsuba \
    -o "$O/pt" --metric table1 --threads 1 --latent-sizes 32 128 256 --no-custom \
    --fig7-texels 64 --adapt 32 --adapt-from 128 256 --adapt-layers 1 2
# encode-time refinement, k = 32 (Table 1's "+ refine 50" row)
$U evaluate --db data/db -o "$O/refine" --metric table1 --threads 1 --latent-sizes 32 \
    --no-custom --refine 50 --fig7-texels 16
cp "$O/db/table1.md" "$O/db/table1.csv" "$O/db/fig7.png" "$O/db/fig7.csv" docs/img/
cp "$O/db/comparison.png" docs/img/fig4_comparison.png
