"""jaxchain.engine's chunk policy: cache-sized chunks on a CPU, one chunk per device elsewhere."""

from jaxchain.engine import DEFAULT_CHUNK, chunk_layout, platform_chunk


def test_chunks_cover_the_batch_evenly_over_devices():
    for batch, devices in ((1, 2), (1000, 2), (4096, 2), (16384, 1), (300, 4)):
        for platform in ("cpu", "gpu"):
            chunk, chunks = chunk_layout(batch, platform_chunk(batch, devices, platform), devices)
            assert chunk * chunks >= batch and chunks % devices == 0
            assert chunk * (chunks - devices) < batch  # no device holds only padding
    assert platform_chunk(4096, 2, "cpu") == DEFAULT_CHUNK
    assert chunk_layout(16384, platform_chunk(16384, 1, "gpu"), 1) == (16384, 1)
