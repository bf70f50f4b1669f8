# psqd on Kubernetes: one pod running the coordinator and, as its child process, the learner
# (StatefulSet `psqd`, the run directory on a PersistentVolumeClaim), and actor pods that join
# the run over gRPC with TLS (Deployment `psqd-actor`). deploy/README.md walks through it; the
# test tests/tests/deploy.rs checks these manifests against each other and against the binaries.
#
# No namespace is named: apply into the namespace of your choice (`kubectl -n NS apply -f`).
# The Secrets `psqd-tls` (ca.pem, server.pem, server.key) and `psqd-token` (token) are made
# by hand (deploy/README.md); nothing here contains key material.
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: psqd-config
  labels:
    app.kubernetes.io/name: psqd
data:
  # deploy/point-nav.toml with only the networking, TLS and token keys changed (the test
  # compares the two). A resumed run reads RUN_DIR/config.toml, not this: an edit here
  # applies to the next fresh run only.
  run.toml: |
    env = "point-nav"          # point-nav | planar-arm
    seed = 0                   # everything else derives its seed from this
    actors = 0                 # no actors in the coordinator's pod: the psqd-actor pods (and any bare actor hosts) join over gRPC
    transport = "grpc"         # actors on other hosts
    listen = "0.0.0.0:50051"   # the coordinator's gRPC API (Service psqd-coordinator)
    learner_listen = "0.0.0.0:50052"         # the learner's data service (Service psqd-learner)
    learner_advertise = "psqd-learner:50052" # where actors reach the learner; the server certificate must name this host
    insecure = false           # TLS below
    metrics_listen = "0.0.0.0:9464"          # Prometheus, GET /metrics (plain HTTP)
    actor_token_file = "/etc/psqd/token/token" # the actors' token, from the Secret psqd-token

    [tls]
    cert = "/etc/psqd/tls/server.pem"
    key = "/etc/psqd/tls/server.key"
    ca = "/etc/psqd/tls/ca.pem"

    # What is learned, as in deploy/point-nav.toml, whose comments say what each key does:
    # obstacle ≻ top_reach ≻ side_reach, each constraint giving up at most `epsilon` of its
    # soft Q-value in every state (in units scaled by its `reward_scale`).
    [[subtasks]]
    name = "obstacle"
    epsilon = 0.5
    value_estimator = "max"

    [[subtasks]]
    name = "top_reach"
    epsilon = 1.5
    reward_scale = 3.0

    [[subtasks]]
    name = "side_reach"
    reward_scale = 3.0

    # How long each phase trains, and how its training episodes start.
    [budgets]
    warmup_episodes = 40
    exploring_starts = 0.5
    pretrain_arbiter_share = 0.0
    train_episode_steps = 0
    pretrain_env_steps = 30000
    adapt_env_steps = 15000
    adapt_offline = false
    adapt_gradient_steps = 15000

    [eval]
    random_starts = 20         # episodes from random starts per evaluation, besides the ten fixed ones
    seed = 12345

    [actor]
    batch_size = 32
    heartbeat_ms = 200

    [supervision]
    max_restarts = 5
    backoff_ms = 250
    heartbeat_timeout_ms = 10000
    checkpoint_every_s = 30
    stable_after_s = 60

    [limits]
    max_abs_obs = 1e4
    max_abs_action = 2.0
    max_abs_reward = 1e4
    max_actors = 16
    ingest_bytes = 268435456

    [learner]
    hidden = [32, 32, 32]
    activation = "tanh"
    q_lr = 1e-3
    gamma = 0.99
    reward_scale = 1.0
    bound_values = true
    bound_masks = true
    batch_size = 64
    tau = 0.0
    hard_update_every = 100
    replay_capacity = 1000000
    updates_per_env_step = 1
    value_estimator = "grid"
    filter_particles = 32
    filter_online = true
    refine_constraints = false
    threads_per_update = 0     # 0: the CPUs the container may use (its CPU limit), split among the subtasks
    seed = 0

    [learner.sampler]
    kind = "grid"
    batch_mixing = false
    value_particles = 400
    svgd_particles = 32
    hidden = [256, 256]
    lr = 1e-4

    [learner.sampler.grid]
    side = 10
    jitter_std = 0.1
---
# Headless: gives the pod its stable name psqd-0.psqd (the StatefulSet's serviceName).
apiVersion: v1
kind: Service
metadata:
  name: psqd
  labels:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
  ports:
    - name: coordinator
      port: 50051
      targetPort: coordinator
    - name: learner
      port: 50052
      targetPort: learner
    - name: metrics
      port: 9464
      targetPort: metrics
---
# What actors dial first (`actor run --coordinator psqd-coordinator:50051`); the server
# certificate must name psqd-coordinator.
apiVersion: v1
kind: Service
metadata:
  name: psqd-coordinator
  labels:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: coordinator
---
# The learner's data service, which the coordinator tells actors to reach as
# learner_advertise = "psqd-learner:50052".
apiVersion: v1
kind: Service
metadata:
  name: psqd-learner
  labels:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 50052
      targetPort: learner
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: psqd
  labels:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: coordinator
spec:
  replicas: 1          # one run, one learner: never more
  serviceName: psqd
  podManagementPolicy: OrderedReady
  selector:
    matchLabels:
      app.kubernetes.io/name: psqd
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: psqd
        app.kubernetes.io/component: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # SIGTERM stops the run cleanly: the learner writes an `interrupted` checkpoint, the
      # coordinator saves run_state.json and summary.json; give it time before SIGKILL.
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # fsGroup makes the volume writable by the user and the 0400 Secret files readable
        # (kubelet adds group read: they arrive as 0440, root:10001).
        fsGroup: 10001
        # Only when the volume's root does not belong to the group yet (its first mount). With
        # the default (Always) the kubelet adds group rw to every file of the run directory on
        # every mount, the tokens included (a run without actor_token_file would then refuse
        # its RUN_DIR/token on resume), and walks the whole volume each time.
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: psqd:0.1.0
          imagePullPolicy: IfNotPresent
          # A fresh `up` refuses a directory that holds a run, and `up --resume` refuses a
          # finished one; so: resume when RUN_DIR/run_state.json exists, start fresh
          # otherwise, and once the run is done keep the container up (idle) so that
          # `kubectl cp` / `kubectl exec` can take the results. `exec` hands the shell's pid
          # to the coordinator, so SIGTERM reaches it.
          command:
            - /bin/sh
            - -c
            - |
              set -eu
              RUN_DIR=/var/lib/psqd/run
              if grep -qs '"phase": "done"' "$RUN_DIR/run_state.json"; then
                echo "psqd: the run in $RUN_DIR is complete; idling (copy the results, then delete the StatefulSet)" >&2
                trap 'kill $! 2>/dev/null; exit 0' TERM INT
                while :; do sleep 3600 & wait $!; done
              fi
              if [ -e "$RUN_DIR/run_state.json" ]; then
                exec coordinator up --resume "$RUN_DIR" --progress lines
              fi
              exec coordinator up --config /etc/psqd/config/run.toml --run-dir "$RUN_DIR" --progress lines
          env:
            # The coordinator's own lines (phases, evaluations, restarts) in `kubectl logs`;
            # the learner logs to RUN_DIR/logs/learner.log.
            - name: RUST_LOG
              value: info
          ports:
            - name: coordinator
              containerPort: 50051
              protocol: TCP
            - name: learner
              containerPort: 50052
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          # Kubernetes' own grpc probe speaks no TLS: ask with `coordinator health`. The
          # server certificate names 127.0.0.1. Startup and liveness also pass once the run
          # is done (the container then idles, with no coordinator to ask); readiness does
          # not, so no actor is sent to a finished run.
          startupProbe:
            exec:
              command:
                - /bin/sh
                - -c
                - >-
                  grep -qs '"phase": "done"' /var/lib/psqd/run/run_state.json ||
                  exec coordinator health --addr 127.0.0.1:50051
                  --ca /etc/psqd/tls/ca.pem --service psqd.v1.Coordinator
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 60   # up to 5 min: a resume verifies every checkpoint first
          readinessProbe:
            exec:
              command:
                - coordinator
                - health
                - --addr
                - 127.0.0.1:50051
                - --ca
                - /etc/psqd/tls/ca.pem
                - --service
                - psqd.v1.Coordinator
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            exec:
              command:
                - /bin/sh
                - -c
                - >-
                  grep -qs '"phase": "done"' /var/lib/psqd/run/run_state.json ||
                  exec coordinator health --addr 127.0.0.1:50051
                  --ca /etc/psqd/tls/ca.pem --service psqd.v1.Coordinator
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            # The learner trains on as many threads as the CPU limit allows
            # (threads_per_update = 0); the coordinator and evaluation need little.
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: run
              mountPath: /var/lib/psqd
            - name: config
              mountPath: /etc/psqd/config
              readOnly: true
            - name: tls
              mountPath: /etc/psqd/tls
              readOnly: true
            - name: token
              mountPath: /etc/psqd/token
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: psqd-config
            items:
              - key: run.toml
                path: run.toml
        - name: tls
          secret:
            secretName: psqd-tls
            defaultMode: 256   # 0400
            items:
              - key: server.pem
                path: server.pem
              - key: server.key
                path: server.key
              - key: ca.pem
                path: ca.pem
        - name: token
          secret:
            secretName: psqd-token
            defaultMode: 256   # 0400
            items:
              - key: token
                path: token
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
  volumeClaimTemplates:
    - metadata:
        name: run
        labels:
          app.kubernetes.io/name: psqd
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 2Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: psqd-actor
  labels:
    app.kubernetes.io/name: psqd
    app.kubernetes.io/component: actor
spec:
  replicas: 2     # `kubectl scale deployment psqd-actor --replicas=N`
  selector:
    matchLabels:
      app.kubernetes.io/name: psqd
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: psqd
        app.kubernetes.io/component: actor
    spec:
      automountServiceAccountToken: false
      # On SIGTERM `actor run` delivers what it collected, tells the coordinator it finished
      # (its slot frees at once) and exits; a learner that does not take the last batches
      # within this leaves the kubelet to kill it.
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001   # the 0400 Secret files arrive as 0440 root:10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: actor
          image: psqd:0.1.0
          imagePullPolicy: IfNotPresent
          # No --actor-id: the coordinator hands out ids. An actor that gets no answer from the
          # coordinator for --coordinator-timeout-s exits, and the Deployment starts it again.
          command:
            - actor
            - run
            - --coordinator
            - psqd-coordinator:50051
            - --token-file
            - /etc/psqd/token/token
            - --ca
            - /etc/psqd/tls/ca.pem
            - --coordinator-timeout-s
            - "120"
          env:
            - name: RUST_LOG
              value: info
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: tls
              mountPath: /etc/psqd/tls
              readOnly: true
            - name: token
              mountPath: /etc/psqd/token
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # The CA alone: an actor holds no server key.
        - name: tls
          secret:
            secretName: psqd-tls
            defaultMode: 256   # 0400
            items:
              - key: ca.pem
                path: ca.pem
        - name: token
          secret:
            secretName: psqd-token
            defaultMode: 256   # 0400
            items:
              - key: token
                path: token
        - name: tmp
          emptyDir:
            sizeLimit: 16Mi
