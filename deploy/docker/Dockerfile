# srdh-server in a container. Build from the repository's root:
#   docker build -f deploy/docker/Dockerfile -t srdh-server .
# The build stage runs the project's own scripts, the ones the test command runs
# (deploy/install-deps.sh, deploy/install-go-tools.sh, deploy/build.sh); the runtime stage holds
# the server, the CLI and grpc-health-probe, on Debian 12, as a non-root user.
FROM debian:12 AS build
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends ca-certificates git sudo && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN deploy/install-deps.sh && deploy/install-go-tools.sh && deploy/build.sh \
 && install -D -m 0755 build/server/srdh-server /opt/srdh/bin/srdh-server \
 && install -D -m 0755 build/client/srdh /opt/srdh/bin/srdh \
 && install -D -m 0755 build/server/srdh-tool /opt/srdh/bin/srdh-tool \
 && install -D -m 0755 .tools/grpc-health-probe /opt/srdh/bin/grpc-health-probe

FROM debian:12-slim
# The shared libraries srdh-server links (Debian 12's runtime packages of deploy/install-deps.sh).
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
      ca-certificates libembree3-3 libtbb12 libopenimageio2.4 libgrpc++1.51 libprotobuf32 libabsl20220623 \
      zlib1g libprometheus-cpp-core1.0 libtinygltf2d libtinyobjloader2rc10 libssl3 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/srdh --create-home srdh
COPY --from=build /opt/srdh/bin/ /usr/local/bin/
USER 10001:10001
WORKDIR /var/lib/srdh
EXPOSE 50051 9464
# Plain gRPC on all interfaces inside the container, for a trial (`docker run -p 50051:50051`).
# Anything else: mount a certificate, a key and a token file and give --tls-cert, --tls-key and
# --auth-tokens instead of --insecure-listen (deploy/k8s does), and the probe's -tls flags.
ENTRYPOINT ["srdh-server"]
CMD ["--listen", "0.0.0.0:50051", "--metrics-listen", "0.0.0.0:9464", "--data-dir", "/var/lib/srdh", "--insecure-listen"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["grpc-health-probe", "-addr=127.0.0.1:50051"]
