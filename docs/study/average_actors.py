"""Average the actors of several policy files of one run into one policy file (round 13 of
docs/study_collisions.md: weight averaging of the kept actors, tried against the target actor).

    python docs/study/average_actors.py OUT.pt runs/NAME/policies/episode_000600.pt ... episode_001000.pt

The header is the last file's, plus the list of files averaged.
"""

import json
import sys

import torch


def main(out: str, files: list[str]) -> None:
    loaded = [torch.load(f, map_location="cpu", weights_only=True) for f in files]
    actor = {
        k: (sum(d["actor"][k].double() for d in loaded) / len(loaded)).to(loaded[0]["actor"][k].dtype)
        for k in loaded[0]["actor"]
    }
    header = {**json.loads(loaded[-1]["header"]), "averaged_from": files}
    torch.save({"header": json.dumps(header), "actor": actor}, out)
    print(f"wrote {out}, the average of {len(files)} actors")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
