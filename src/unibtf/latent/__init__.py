"""Applications of the shared latent space: mipmaps (`mipmap`), texture synthesis by
image quilting (`quilting`), t-SNE maps (`embedding`) and material blends (`blend`)."""
