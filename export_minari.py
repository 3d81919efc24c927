"""Write a dataset into the local Minari store (docs/datasets.md, Minari).

Then `minari.load_dataset(NAME)` opens it (`recover_environment()` gives the env of the
dataset's world, PointMazeNav-v0 or a PointMaze maze's; each episode's reset options hold its
layout, start and goal tiles), and every training script reads
it with `--dataset minari:NAME`, getting exactly the arrays of the .npz. The store is
$MINARI_DATASETS_PATH, else ~/.minari/datasets.

    python export_minari.py --dataset optimal.npz --name horible/optimal-v0
    python bc.py --dataset minari:horible/optimal-v0
    python export_minari.py --world pointmaze-large --dataset pm.npz --name horible/pm-large-v0
"""

from __future__ import annotations

from dataclasses import dataclass

import cli
import dataset_io
import worlds


@dataclass
class Args:
    dataset: str = "optimal.npz"
    """the .npz dataset to export (collect_data.py writes one)"""
    name: str = "horible/optimal-v0"
    """the Minari dataset id to write: [NAMESPACE/]NAME[-vVERSION]; it must not exist yet"""
    world: worlds.WorldName = worlds.DEFAULT_WORLD
    """the dataset's world (a dataset of another world is refused)"""


def main(args: Args) -> None:
    dataset_io.check_minari_name(args.name, "--name")
    world = worlds.get_world(args.world)
    dataset_io.export_minari(args.name, dataset_io.load_dataset_or_exit(args.dataset, world),
                             args.dataset)


if __name__ == "__main__":
    main(cli.parse(Args))
