# Sourced by scripts/projection-loo.sh and scripts/projection-own-run.sh (from the repository
# root): the dejavu binary B, the cache flag C (from CACHE), the shipped datasets' folders and the
# dataset configs D.
B=${DEJAVU_BIN:-target/release/dejavu}
C=()
if [ -n "${CACHE:-}" ]; then C=(--cache "$CACHE"); fi
S=${DEJAVU_DATA_ROOT:-../shared/datasets}
GP=$S/gardens_point_walking; L6=$S/lip6_outdoor/images; CO=$S/vprbench_corridor; D=configs/datasets
