# A SLURM node of the test cluster (tests/cluster/run.sh): the project as the compose farm
# installs it (docker/trainer.Dockerfile, with the generator's extras too: a farm node runs
# both), plus Debian's slurmctld, slurmd, the client and munge. One image for the controller
# and the compute nodes; node.sh starts the daemons of its role.
ARG BASE=hinted-cluster/project:test
FROM ${BASE}
USER root
RUN set -eu; apt-get update -qq; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurmctld slurmd slurm-client munge procps iproute2 >/dev/null; \
    rm -rf /var/lib/apt/lists/* /var/cache/apt/*
ENV SLURM_CONF=/cluster/slurm.conf
COPY node.sh /usr/local/bin/hinted-cluster-node
ENTRYPOINT ["/usr/local/bin/hinted-cluster-node"]
