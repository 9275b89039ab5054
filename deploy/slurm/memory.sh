# Sourced by autombpo.sbatch and worker.sbatch (after their sizing variables and `say`): the
# memory a node of the job needs at the processes' measured peaks (deploy/README.md, "Sizing"),
# set against what the job was given (--mem, SLURM_MEM_PER_NODE). Each figure can be set in the
# job's environment for a run whose envs or shapes differ.
MEM_PER_SLOT_MIB="${MEM_PER_SLOT_MIB:-2048}"            # one MBPO instance; 872 MiB peak at paper-hopper, full k = 15 pool
MEM_PER_WORKER_MIB="${MEM_PER_WORKER_MIB:-256}"         # a worker process beside its slots; 148-205 MiB peak with one smoke slot
MEM_PER_ENV_SERVER_MIB="${MEM_PER_ENV_SERVER_MIB:-512}" # 59 MiB of imports, ~30 MiB per PyBullet env (8 slots' envs)
MEM_LEARNER_MIB="${MEM_LEARNER_MIB:-1024}"              # the learner and router; 161-217 MiB peak with 32 workers

# worker_node_mib: what a worker node's worker processes, slots and env servers need.
worker_node_mib() {
    echo $(( ${WORKERS_PER_NODE:-1} * MEM_PER_WORKER_MIB + SLOTS_PER_NODE * MEM_PER_SLOT_MIB + ENV_SERVERS_PER_NODE * MEM_PER_ENV_SERVER_MIB ))
}
# check_memory NEED_MIB: a warning when the job gives each node less than NEED_MIB; nothing when
# it asked for no memory per node (--mem-per-cpu, or the cluster's default).
check_memory() {
    local given="${SLURM_MEM_PER_NODE:-}"
    [[ "$given" =~ ^[0-9]+$ ]] && [ "$given" -gt 0 ] || return 0
    [ "$given" -ge "$1" ] \
        || say "warning: --mem gives each node $given MiB, below the $1 MiB its processes need at their measured peaks (MEM_PER_SLOT_MIB=$MEM_PER_SLOT_MIB per slot, deploy/README.md \"Sizing\"): raise --mem, or lower SLOTS_PER_NODE"
}
