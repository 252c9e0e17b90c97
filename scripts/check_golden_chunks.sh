#!/usr/bin/env bash
# Reruns the first chunk of committed sweeps of each kind into a scratch folder and compares the
# per-trial returns with the committed chunk, episode by episode: the check that a refactor of the
# search, the models or the agents leaves every committed result reproducible.
#   bash scripts/check_golden_chunks.sh [bayes] [oracle] [cash_in] [learned]   (default: the first three)
# Prints one line per kind ("identical" or the first differing episode) and exits 1 on a difference.
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
scratch=$(mktemp -d)
kinds=("$@"); [ ${#kinds[@]} -eq 0 ] && kinds=(bayes oracle cash_in)
status=0
for kind in "${kinds[@]}"; do
  case $kind in
    bayes)    sweep=best_bayes_all; row=bayes_planner_500
              flags="--search=configs/search.py:best_learned --search.c1=0.57 --search.c2=16.15 --search.belief_particles=0 --bayes_planner --nooracle_planner --nobaselines --expansions=500 --first=50 --batch=50" ;;
    oracle)   sweep=best_oracle_all; row=oracle_planner_500
              flags="--search=configs/search.py:best_oracle --nobayes_planner --oracle_planner --nobaselines --expansions=500 --first=50 --batch=50" ;;
    cash_in)  sweep=table1_bayes_ours; row="bayes_planner_100 oracle random_heuristic"
              flags="--search=configs/search.py:main_job --bayes_planner --nooracle_planner --baselines --expansions=100 --first=50 --batch=50" ;;
    learned)  sweep=cpu_icl_planner; row=planner_100
              flags="--search=configs/search.py:default --checkpoint=artifacts/cpu_world_model_icl --nobayes_planner --nooracle_planner --nobaselines --expansions=100 --first=50 --batch=50" ;;
    *) echo "check_golden_chunks: unknown kind '$kind'; expected bayes, oracle, cash_in or learned" >&2; exit 2 ;;
  esac
  python experiments/evaluate_planner.py $flags --output_dir="$scratch/$kind" > "$scratch/$kind.log" 2>&1 \
    || { echo "$kind: evaluate_planner failed (log: $scratch/$kind.log)"; status=1; continue; }
  for r in $row; do
    python - "$sweep" "$r" "$scratch/$kind" "$kind" <<'PY' || status=1
import json, sys
sweep, row, scratch, kind = sys.argv[1:]
committed = json.load(open(f"docs/sweeps/{sweep}/chunks/{row}/000000.json"))["trial_returns"]
rerun = json.load(open(f"{scratch}/chunks/{row}/000000.json"))["trial_returns"]
n = min(len(committed), len(rerun))  # A baseline's committed chunk may hold more episodes.
diff = [i for i, (a, b) in enumerate(zip(committed[:n], rerun[:n])) if a != b]
if n == 0 or diff:
  print(f"{kind} {row}: DIFFERS from docs/sweeps/{sweep} (episodes {diff[:5]} of {n})")
  sys.exit(1)
print(f"{kind} {row}: identical to docs/sweeps/{sweep} on its first {n} episodes")
PY
  done
done
exit $status
