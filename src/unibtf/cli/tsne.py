"""``unibtf tsne INPUTS...``: a t-SNE map of the shared latent space (paper Fig. 1)."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("tsne")
class Tsne:
    """t-SNE (openTSNE) of texels' latent vectors across materials, coloured by material
    and by class, as a PNG (plus OUT.json with nearest-neighbour agreement scores).
    Texels are subsampled (--per-material) to keep t-SNE fast.

    Example: unibtf tsne synth:wood:12 synth:stone:12 synth:fabric:12 -o tsne.png
    """

    inputs: list[str] = arg(help="latent maps, BTFs, or synth:CLASS:INDEX[:TEXELS]",
                            positional=True, metavar="LATENTS_OR_BTF")
    output: Path = arg(Path("tsne.png"), help="output PNG", short="-o")
    model: str = arg("default", help="model .safetensors, or 'default' for the shipped one")
    latent_size: int = arg(32, help="latent size of the shipped model to load")
    per_material: int = arg(250, help="random texels per material")
    seed: int = arg(0, help="random seed (subsampling and t-SNE)")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..errors import UnibtfError
        from ..latent.embedding import write_latent_map
        from ..latent.source import is_latent_file, load_codec, load_material
        from ..output_paths import check_outputs

        check_outputs([self.output, self.output.with_suffix(".json")], [*self.inputs, self.model])
        codec = None
        if not all(is_latent_file(s) for s in self.inputs):
            codec = load_codec(self.model, self.latent_size)
        maps, classes = {}, {}
        for spec in self.inputs:
            src = load_material(spec, codec)
            if src.meta.get("adapted"):
                raise UnibtfError(f"{spec}: latents adapted to one material (encode --adapt) "
                                  "live in its own space, not the shared one the map compares; "
                                  "encode with the universal model")
            name = src.name or Path(spec).stem
            maps[name] = src.latents
            classes[name] = src.material_class or name.rstrip("0123456789") or name
        emb = write_latent_map(self.output, maps, classes, self.per_material, self.seed)
        s = emb.scores
        print(f"{s['texels']} texels of {len(maps)} materials; nearest neighbour in latent space "
              f"same material {s['nn_same_material_latent']:.3f}, same class "
              f"{s['nn_same_class_latent']:.3f}")
        print(f"wrote {self.output} and {self.output.with_suffix('.json')}")
        return 0
