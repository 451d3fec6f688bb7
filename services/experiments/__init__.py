"""What a researcher does around runs: sweeps of variants x seeds, TensorBoard/CSV export, policy videos.

    sweep      run every (variant, seed) through `spf up` on one shared router; resumable; results table + curves
    export     TensorBoard event files and CSV from recordings (scalars by service, stepped by global env steps)
    live       the live TensorBoard writer of `spf up --tensorboard` (a bus subscriber, like the recorder)
    video      deterministic episodes rendered offscreen by MuJoCo into an MP4 with the return drawn on it
    cli        the `spf sweep | export | video | tensorboard-writer` commands

Recordings are read through `services.recording.reader` (open_recording, iter_messages), never parsed here.
"""
