# Debian bookworm with Debian's SUMO 1.15 (CI's second leg), marl-hss-sumo installed (not editable) in a venv that
# sees Debian's libsumo, run as the user `marl`.
#   docker build -t marl-hss-sumo .                                  torch's CPU build (recommended)
#   docker build --build-arg TORCH_INDEX_URL= -t marl-hss-sumo .     torch from PyPI (on x86-64 Linux: CUDA, GBs)
#   docker run --rm marl-hss-sumo doctor
#   docker run --rm --read-only --tmpfs /tmp marl-hss-sumo stress --episodes 1
FROM debian:bookworm-slim
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
COPY scripts/install_debian_sumo.sh /tmp/
RUN bash /tmp/install_debian_sumo.sh && rm -rf /var/lib/apt/lists/* /tmp/install_debian_sumo.sh \
    && useradd --create-home --uid 1000 marl
# only what the package is built from (.dockerignore keeps the rest out of the build context)
COPY pyproject.toml README.md LICENSE CHANGELOG.md /tmp/marl-hss-sumo/
COPY marl_hss_sumo /tmp/marl-hss-sumo/marl_hss_sumo
COPY scenarios /tmp/marl-hss-sumo/scenarios
COPY networks /tmp/marl-hss-sumo/networks
# torch first, from TORCH_INDEX_URL when given, at the version pyproject.toml pins; then the package, which finds
# that torch installed
RUN /usr/bin/python3 -m venv --system-site-packages /opt/venv \
    && cd /tmp/marl-hss-sumo \
    && if [ -n "$TORCH_INDEX_URL" ]; then \
         torch=$(/opt/venv/bin/python -c 'import tomllib; deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]; print(next(d for d in deps if d.startswith("torch")))') \
         && /opt/venv/bin/pip install --no-cache-dir --index-url "$TORCH_INDEX_URL" "$torch"; \
       fi \
    && /opt/venv/bin/pip install --no-cache-dir . \
    && cd / && rm -rf /tmp/marl-hss-sumo
ENV PATH=/opt/venv/bin:$PATH \
    NUMBA_CACHE_DIR=/home/marl/.cache/numba
USER marl
WORKDIR /home/marl
# the network, the route file and the compiled kernels, built once into the user's caches. Under --read-only numba
# cannot use its cache (it must be writable): the kernels compile into /tmp, or in each process where /tmp is
# read-only too; the network and route file are then read from here (docs/reliability.md)
RUN marl-hss-sumo build-net && marl-hss-sumo stress --episodes 1 > /dev/null
ENTRYPOINT ["marl-hss-sumo"]
CMD ["--help"]
