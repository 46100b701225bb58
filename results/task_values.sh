# Sourced by results/vary.sh and results/retune_apf.sh: checks KEY (an env.* key; or eval.shield where KEY_SHIELD is
# set, as vary.sh sets it) and VALUES (names a folder can carry), and sets EVAL_SEED, PREFIX (a value's folder is
# <PREFIX><value>), OUT and RUNS. WANT says what the values are for, in the message when none are given.
KEY=${KEY:-}
VALUES=${VALUES:-}
keys='^env\.[a-z_]+$' also=""
[[ -z "${KEY_SHIELD:-}" ]] || { keys+='|^eval\.shield$'; also=" or eval.shield"; }  # vary.sh: the filter's modes
[[ "$KEY" =~ $keys ]] || { echo "error: KEY: '$KEY' is not an env.* key (e.g. KEY=env.pattern)$also" >&2; exit 2; }
[[ -n "$VALUES" ]] || { echo "error: VALUES: give the values of $KEY $WANT" >&2; exit 2; }
for value in $VALUES; do
  [[ "$value" =~ ^[A-Za-z0-9_.+-]+$ ]] || { echo "error: VALUES: '$value' cannot name a folder" >&2; exit 2; }
done
EVAL_SEED=${EVAL_SEED:-3}
PREFIX=${PREFIX:-${KEY#env.}_}      # the folder of a value: <PREFIX><value> (pattern_v, trees20)
OUT=${OUT:-results/${KEY#env.}/eval_seed$EVAL_SEED}
RUNS=${RUNS:-outputs/${KEY#env.}/eval_seed$EVAL_SEED}
