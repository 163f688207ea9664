#!/usr/bin/env bash
# usage: proof.sh SRC_DIR OUT_DIR  -- the restructure's identity commands, each from an empty folder
set -u
SRC=$1; OUT=$2; mkdir -p "$OUT"
export OMP_NUM_THREADS=1 MUJOCO_GL=egl PYTHONUNBUFFERED=1
COMMON="--no-cuda --env-id BreakoutNoFrameskip-v4 --seed 1 --num-envs 2 --total-timesteps 4000 --log-interval 40"
PREF="--num-labels 10 --initial-labels 4 --label-buffer-size 8 --pretrain-epochs 3 --pool-size 400 --reward-batch-size 4 --reward-norm-steps 8 --reward-pairs-per-step 0.05 --reward-publish-every 1 --no-async-reward"
run() { name=$1; shift; d=$(mktemp -d); (cd "$d" && python "$SRC/$@" > "$OUT/$name.log" 2>&1); echo "$name rc=$?"; rm -rf "$d"; }
run atari-pref prefa2c_atari.py $COMMON $PREF
run atari-env prefa2c_atari.py $COMMON --reward-source env
run atari-stoc-diverse prefa2c_atari.py $COMMON $PREF --teacher stoc --teacher-eps 0.1 --query-selection diverse
run atari-skip-equal-myopic prefa2c_atari.py $COMMON $PREF --teacher skip --teacher-equal 0.1 --teacher-gamma 0.9
run atari-regression-random prefa2c_atari.py $COMMON $PREF --reward-loss regression --query-selection random
run hopper-env prefppo_continuous.py --env-id Hopper-v5 --seed 1 --total-timesteps 100000 --reward-source env --no-cuda
run hopper-pref prefppo_continuous.py --env-id Hopper-v5 --seed 1 --total-timesteps 100000 --no-cuda
