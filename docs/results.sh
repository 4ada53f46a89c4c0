#!/usr/bin/env bash
# Regenerates every table and figure of the README's "Results" section (about 6 minutes on 2 cores).
# Run from the repository root in the installed environment: bash docs/results.sh
# The committed tables were computed with 2 torch threads (--threads 2); float reductions, hence the last
# digits of a chaotic swarm's metrics, depend on the thread count.
set -euo pipefail
METHODS=meanshift,shipped,shipped-authors,shipped-mdr,shipped-airl,prior
UNSEEN=docs/shapes/star.png,docs/shapes/ring.png,docs/shapes/arrow.png,docs/shapes/zigzag.png
for protocol in per-shape sequential; do
  lamarl experiment compare --methods "$METHODS" --shapes A..Z,plus --protocol "$protocol" --steps 300 --seed 0 \
    --threads 2 -o "docs/table_i/$protocol" --json > /dev/null
  lamarl experiment compare --methods "$METHODS" --shapes "$UNSEEN" --protocol "$protocol" --steps 300 --seed 0 \
    --threads 2 -o "docs/table_i/unseen-$protocol" --json > /dev/null
done
python docs/study/figures.py docs/table_i/per-shape/table.json docs/table_i/per-shape.png
python docs/study/figures.py docs/table_i/sequential/table.json docs/table_i/sequential.png
lamarl experiment compare --methods meanshift,shipped,shipped-mdr,shipped-airl --shapes R --steps 300 --seed 0 \
  --threads 2 -o /tmp/lamarl-fig5 --fig5 docs/table_i/fig5.png --figure-shapes L,A,M,A,R,L --json > /dev/null
lamarl eval shipped --protocol sequential --shapes R,L,plus,B,O,T --png docs/lamarl_trajectories.png > /dev/null
lamarl demo --steps 200 --no-gif --out /tmp/lamarl-demo > /dev/null && cp /tmp/lamarl-demo/trajectories.png docs/demo_trajectories.png \
  && cp /tmp/lamarl-demo/metrics.md docs/demo_metrics.md
for protocol in sequential per-shape; do
  lamarl eval shipped-real-robots --shapes A..Z,plus --protocol "$protocol" --steps 300 --seed 0 --json \
    > "docs/real_robots/lamarl_$protocol.json"
  lamarl eval --controller meanshift --setting real-robots --shapes A..Z,plus --protocol "$protocol" --steps 300 \
    --seed 0 --json > "docs/real_robots/meanshift_$protocol.json"
done
echo "wrote docs/table_i/{per-shape,sequential,unseen-per-shape,unseen-sequential}/table.md and the figures"
