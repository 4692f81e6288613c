#!/bin/bash
# The training farm as one SLURM job: generators, the trainer, its evaluation.
# Written by: hinted-farm slurm --out /shared/runs/paper --nodes 2 --gpus-per-node 4 --generators 32 --trainer-cpus 16 --mem-per-cpu 4G --time 24:00:00 --partition gpu --python /shared/venvs/hinted/bin/python --train-arg=--backbone=googlenet --train-arg=--pretrained --generator-arg=--width=224 --generator-arg=--height=224
# (orchestration/slurm.py says what each part does and why)
#SBATCH --job-name=hinted-farm
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --signal=B:TERM@120
#SBATCH --output=/shared/runs/paper/logs/slurm-%j.out
#SBATCH --open-mode=append
#SBATCH --requeue
#SBATCH --gpus-per-node=4
#SBATCH --partition=gpu
#SBATCH --mem-per-cpu=4G

set -uo pipefail
unset HINTED_SLURM_KEYS  # a resubmitted job inherits its parent's environment
export HINTED_SLURM_OUT=/shared/runs/paper
export HINTED_SLURM_SCRIPT=/shared/runs/paper/farm.sbatch
export HINTED_SLURM_KINDS='hinted_residual posenet2'
export HINTED_SLURM_STEPS=500000
export HINTED_SLURM_PROCS=4
export HINTED_SLURM_GPUS=4
export HINTED_SLURM_WORLD=8
export HINTED_SLURM_TRAIN_ARGS='--backbone=googlenet --pretrained'
export HINTED_SLURM_GENERATOR_ARGS='--width=224 --height=224'
export HINTED_SLURM_EVAL_ARGS=''
export HINTED_SLURM_RESUBMITS=20
export HINTED_SLURM_PYTHON=/shared/venvs/hinted/bin/python
PY="$HINTED_SLURM_PYTHON"
SRUN=(srun --kill-on-bad-exit=0 --mem-per-cpu=4G)
say() { echo "hinted-farm slurm [job $SLURM_JOB_ID $(date +%H:%M:%S)]: $*"; }
mkdir -p "$HINTED_SLURM_OUT/logs"

# addresses from SLURM's environment: the allocation's hosts, the ports from the job id
HINTED_SLURM_HOSTS="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | tr "\n" " ")"
export HINTED_SLURM_HOSTS
export HINTED_SLURM_PORT=$((20000 + (SLURM_JOB_ID % 4000) * 10))
nodes=$(echo $HINTED_SLURM_HOSTS | wc -w)
curve=auto
if [ "$curve" = on ] || { [ "$curve" = auto ] && [ "$nodes" -gt 1 ]; }; then
    if [ ! -d "$HINTED_SLURM_OUT/keys/trainer" ]; then
        "$PY" -m orchestration.farm keys "$HINTED_SLURM_OUT/keys" >/dev/null || exit 1
    fi
    export HINTED_SLURM_KEYS="$HINTED_SLURM_OUT/keys"
fi
say "hosts $HINTED_SLURM_HOSTS; stream ports from $HINTED_SLURM_PORT; CURVE ${HINTED_SLURM_KEYS:-off}; resubmission ${HINTED_SLURM_RESUBMIT:-0} of $HINTED_SLURM_RESUBMITS"

# SIGTERM to a step's tasks alone (scancel of a step id sends the signal and nothing
# else; SIGTERM to srun would end the step after KillWait, saved or not)
signal_step() {
    local step
    step=$(squeue -h -s -j "$SLURM_JOB_ID" -o "%i %j" | awk -v n="$1" '$2 == n {print $1}')
    [ -n "$step" ] && scancel --signal=TERM "$step"
}
stopping=0
on_term() {
    stopping=1
    say "SIGTERM (the time limit is near, or scancel): stopping the trainer, which saves a checkpoint"
    signal_step hinted-trainer
}
trap on_term TERM INT

# the generators: no GPU, one CPU each, in blocks over the nodes (task 0 on the first,
# which also serves the evaluation set); each restarts its generator when it dies
"${SRUN[@]}" --ntasks=32 --ntasks-per-node=16 --cpus-per-task=1 --gres=none --distribution=block \
    --job-name=hinted-generators \
    --output="$HINTED_SLURM_OUT/logs/slurm-%j-generator-%t.log" \
    "$PY" -m orchestration.slurm generator &
generators=$!

# the trainer: one task a node, torchrun inside it; each kind in turn
"${SRUN[@]}" --kill-on-bad-exit=1 --ntasks-per-node=1 --cpus-per-task=16 --job-name=hinted-trainer \
    --output="$HINTED_SLURM_OUT/logs/slurm-%j-trainer-%n.log" \
    "$PY" -m orchestration.slurm trainer &
trainer=$!
wait "$trainer"; rc=$?
while kill -0 "$trainer" 2>/dev/null; do wait "$trainer"; rc=$?; done
asked=$stopping  # a stop asked before the trainer ended: the time limit, or scancel
say "the trainer step ended with status $rc"

finish() {
    signal_step hinted-generators
    for _ in $(seq 60); do kill -0 "$generators" 2>/dev/null || break; sleep 0.5; done
    kill -TERM "$generators" 2>/dev/null  # srun ends what is left
    wait "$generators" 2>/dev/null
    say "the generators are stopped; exit $1"
    exit "$1"
}
if [ "$rc" = 0 ]; then
    say "training done; evaluating"
    "${SRUN[@]}" --nodes=1 --ntasks=1 --cpus-per-task=16 \
        --output="$HINTED_SLURM_OUT/logs/slurm-%j-evaluate.log" \
        "$PY" -m orchestration.slurm evaluate
    finish $?
fi
# a job SLURM itself requeued (a node failed, or scontrol requeue) runs again under its
# own id, its Restarts count past this run's: a resubmission would be a second job on
# the same run folder, and the trainer's failure is the lost node's
requeued() {
    local shown restarts
    shown=$(scontrol show job "$SLURM_JOB_ID" 2>/dev/null)
    restarts=$(grep -o "Restarts=[0-9]*" <<<"$shown")
    [ "${restarts#Restarts=}" -gt "${SLURM_RESTART_COUNT:-0}" ] 2>/dev/null && return 0
    grep -Eq "JobState=(NODE_FAIL|REQUEUE[A-Z_]*)|Reason=NodeDown" <<<"$shown"
}
# the controller requeues a job only once the lost node has been silent for its
# SlurmdTimeout, and then signals every process of this script (the check in flight
# dies with it): a trainer that failed unasked, on an allocation with a node that does
# not answer, waits for that verdict rather than resubmitting or failing early
if [ "$rc" != 3 ] && [ "$asked" = 0 ] && ! requeued; then
    if ! timeout 45 srun --overlap --gres=none --nodes="$nodes" --ntasks="$nodes" \
        --ntasks-per-node=1 --cpus-per-task=1 true >/dev/null 2>&1; then
        limit=$(scontrol show config 2>/dev/null | awk '$1 == "SlurmdTimeout" {print $3}')
        limit=$(( ${limit:-300} + 60 ))
        say "a node of the allocation does not answer: waiting up to $limit s for SLURM to requeue the job"
        for _ in $(seq "$limit"); do requeued && break; sleep 1; done
    fi
fi
# a stop the trainer did not end with its own status may be the requeue's signal
for _ in $(seq $([ "$rc" = 3 ] && echo 1 || echo 5)); do
    if requeued; then
        say "the trainer step ended (status $rc) and SLURM requeued this job: it resumes from the checkpoints when its nodes are back; no resubmission"
        finish 0
    fi
    [ "$rc" = 3 ] || sleep 1
done
# resubmitted after a stop asked before the trainer ended (a signal after its failure
# is the requeue's, or a scancel of a failed run)
if [ "$rc" = 3 ] || [ "$asked" = 1 ]; then
    n=${HINTED_SLURM_RESUBMIT:-0}
    if [ "$n" -lt "$HINTED_SLURM_RESUBMITS" ]; then
        # the next job starts once this one has ended, however it ends, and resumes
        next=$(sbatch --parsable --dependency=afterany:$SLURM_JOB_ID \
            --export=ALL,HINTED_SLURM_RESUBMIT=$((n + 1)) "$HINTED_SLURM_SCRIPT")
        say "stopped with checkpoints; resubmitted as job $next, which resumes"
    else
        say "stopped with checkpoints; $n resubmissions made, none left: submit $HINTED_SLURM_SCRIPT again to resume"
    fi
    finish 0
fi
say "the trainer failed (status $rc; not a signal): not resubmitted, see $HINTED_SLURM_OUT/logs"
finish 1
