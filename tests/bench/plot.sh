#!/usr/bin/env bash
# Turns srdh-experiment's output into PNGs with gnuplot (Debian: gnuplot-nox):
#   bars.png          steps per shadow ray per scene: best SAH order, SRDH (16x16), SRDH (all), oracle
#   curve.png         ray-set size against step reduction and SRDH build time
#   heatmap-<s>.png   per-pixel steps per shadow ray, SAH (best order) next to SRDH, one colour scale
#   trades.png        speed against accuracy for the query switches (srdh-bench-trades: trades.csv)
# Usage: tests/bench/plot.sh [DIR]   (default tests/bench/results)
set -euo pipefail
dir="${1:-$(dirname "$0")/results}"
command -v gnuplot >/dev/null || { echo "plot.sh: gnuplot missing (apt-get install gnuplot-nox)" >&2; exit 1; }
cd "$dir"

gnuplot <<'GP'
set terminal pngcairo size 1400,560 font ",11"
set output "bars.png"
set title "Traversal steps per shadow ray (1024x1024 view rays; lower is better)"
set style data histograms
set style histogram clustered gap 1
set style fill solid 0.85 border -1
set boxwidth 0.9
set xtics rotate by -35 scale 0
set ylabel "steps per ray"
set key top left
set grid ytics
set xrange [-0.6:*]
plot "bars.dat" using 2:xtic(1) title "SAH, best fixed order", \
     "" using 3 title "SRDH, 16x16 pre-render", \
     "" using 4 title "SRDH, all rays", \
     "" using 5 title "oracle order on the SAH tree"
GP

scenes=$(tail -n +2 curve.csv | cut -d, -f1 | sort -u | tr '\n' ' ')
gnuplot -e "scenes='$scenes'" - <<'GP'
set terminal pngcairo size 1400,560 font ",11"
set output "curve.png"
set datafile separator ","
set multiplot layout 1,2 title "Speed for accuracy: SRDH trained on pre-render ray sets of 8^2..128^2 pixels and on all rays"
set logscale x
set xlabel "training rays"
set ylabel "step reduction vs best SAH order (%)"
set grid
set key bottom right font ",9"
plot for [s in scenes] "curve.csv" using ($3):(strcol(1) eq s ? 100*$5 : 1/0) with linespoints title s
set ylabel "SRDH build time / SAH build time"
set logscale y
set key top left font ",9"
plot for [s in scenes] "curve.csv" using ($3):(strcol(1) eq s ? $8 : 1/0) with linespoints title s
unset multiplot
GP

for sah in *_sah.dat; do
  [[ -e $sah ]] || continue
  s=${sah%_sah.dat}
  # One colour scale for both: up to the 99th percentile of all pixels (a few outliers
  # would otherwise darken everything).
  max=$(cat "$sah" "${s}_srdh.dat" | tr ' ' '\n' | sort -g | awk '{v[NR]=$1} END{print v[int(NR*0.99)]}')
  gnuplot -e "s='$s'; cmax=$max" - <<'GP'
set terminal pngcairo size 1300,620 font ",11"
set output "heatmap-".s.".png"
set multiplot layout 1,2 title "Traversal steps per shadow ray, per pixel: ".s
set size ratio -1
set yrange [*:*] reverse
unset xtics; unset ytics
set palette defined (0 "#000004", 0.25 "#51127c", 0.5 "#b73779", 0.75 "#fc8961", 1 "#fcfdbf")
set cbrange [0:cmax]
set cblabel "steps per shadow ray"
set title "SAH tree, best fixed order"
plot s."_sah.dat" matrix with image notitle
set title "SRDH tree (trained on all rays)"
plot s."_srdh.dat" matrix with image notitle
unset multiplot
GP
done
ls -1 "$PWD"/*.png

# staleness.png (srdh-experiment --held-out): steps per ray along a camera path moving away
# from the training view, SRDH tree against the best fixed SAH order, one panel per scene.
if [ -f staleness.csv ]; then
  scenes=$(tail -n +2 staleness.csv | cut -d, -f1 | sort -u)
  n=$(echo "$scenes" | wc -l)
  rows=$(( (n + 4) / 5 ))
  {
    echo "set terminal pngcairo size 1600,$((rows * 300)) font ',9'"
    echo "set output 'staleness.png'"
    echo "set datafile separator ','"
    echo "set multiplot layout $rows,5 title 'Staleness: steps per shadow ray as the camera moves away from the training view (16x16 training rays)'"
    echo "set xlabel 'camera moved (% of the scene diagonal)'"
    echo "set ylabel 'steps/ray'"
    echo "set key bottom right"
    echo "set grid"
    for s in $scenes; do
      col=$(head -1 staleness.csv | tr ',' '\n' | grep -nx srdh | cut -d: -f1)
      echo "set title '$s'"
      echo "plot 'staleness.csv' using (stringcolumn(1) eq '$s' ? 100*\$2 : 1/0):4 with linespoints title 'best fixed SAH', \
                '' using (stringcolumn(1) eq '$s' ? 100*\$2 : 1/0):$col with linespoints title 'SRDH'"
    done
    echo "unset multiplot"
  } | gnuplot
fi

# trades.png (srdh-bench-trades --csv trades.csv, srdh-experiment's curve.csv): speed against
# accuracy, one panel per trade with more than two settings, and alpha's two settings per scene.
if [ -f trades.csv ] && [ -f curve.csv ]; then
  scenes=$(tail -n +2 trades.csv | cut -d, -f1 | sort -u | tr '\n' ' ')
  curve_scenes=$(tail -n +2 curve.csv | cut -d, -f1 | sort -u | tr '\n' ' ')
  gnuplot <<GP
set terminal pngcairo size 1800,560 font ",10"
set output "trades.png"
set datafile separator ","
set multiplot layout 1,3 title "Speed against accuracy (docs/TRADES.md)"
set grid
set key outside right top
set title "Ray set size (srdh-experiment's curve): steps saved against training rays"
set xlabel "training rays (log); the build's price grows with them (curve.png, right)"
set ylabel "steps per ray below the best SAH order (%)"
set logscale x
plot for [s in "$curve_scenes"] "curve.csv" using (strcol(1) eq s ? \$3 : 1/0):(strcol(1) eq s ? 100*\$5 : 1/0) with linespoints title s
unset logscale x
set title "stats: off, sampled 1%, sampled 10%, exact"
set xlabel "rays whose work is counted (%)"
set ylabel "speed relative to stats off"
set yrange [0.6:1.1]
plot for [s in "$scenes"] "trades.csv" using (strcol(1) eq s && strcol(2) eq "stats" ? 100*(1-\$6) : 1/0):(\$5) with linespoints title s
set title "alpha: exact (0 wrong) and opaque"
set xlabel "answers that differ from exact (%)"
set ylabel "speed relative to exact (wide8)"
set yrange [0.8:*]
set logscale x
set xrange [0.001:100]
plot for [s in "$scenes"] "trades.csv" using (strcol(1) eq s && strcol(2) eq "alpha" ? (\$6 > 0 ? 100*\$6 : 0.001) : 1/0):(\$5) with linespoints title s
unset multiplot
GP
fi
