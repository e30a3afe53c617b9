"""What datagen and training share but inference never imports: the dataset format, the build lock, the Dask
client, real camera rigs and captures, bundles, the shared data folder."""
