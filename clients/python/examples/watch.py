import sys

from dejavu_client import Client

client = Client(sys.argv[1] if len(sys.argv) > 1 else "configs/default.toml")
print(f"watching {client.service('closures')} (Ctrl-C to stop)", flush=True)
while True:
    client.wait(timeout=1.0)  # sleeps until the mapper publishes (or 1 s passes)
    for c in client.closures():
        print(
            f"frame {c.query_seq} revisits frame {c.match_seq} "
            f"(distance {c.distance:.4f}, confidence {c.confidence:.3f})",
            flush=True,
        )
