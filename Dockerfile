# Debian bookworm with Debian's SUMO 1.15 (the CI's second leg), marl-hss-sumo installed in a venv that sees
# Debian's libsumo. Build: docker build -t marl-hss-sumo .   Run: docker run --rm marl-hss-sumo doctor
FROM debian:bookworm-slim
WORKDIR /opt/marl-hss-sumo
COPY scripts/install_debian_sumo.sh scripts/
RUN bash scripts/install_debian_sumo.sh && rm -rf /var/lib/apt/lists/*
COPY . .
RUN /usr/bin/python3 -m venv --system-site-packages /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir -e . \
    && /opt/venv/bin/marl-hss-sumo build-net
ENV PATH=/opt/venv/bin:$PATH
ENTRYPOINT ["marl-hss-sumo"]
CMD ["--help"]
