"""What a researcher does around runs: sweeps of variants x seeds, TensorBoard/CSV export, policy videos.

    sweep           run every (variant, seed) through `spf up` on one shared router; resumable
    sweep_plan      what a sweep runs: the spec, run ids, each run's recipe (validated first), the folders
    sweep_progress  the live table of the runs, fed from the bus; each run's progress.json
    sweep_status    `spf sweep status`: where each run stands, read from the sweep's folder
    sweep_report    `spf sweep report`: results table + curves from the recordings
    export          TensorBoard event files and CSV from recordings (scalars by service, stepped by global env steps)
    live            the live TensorBoard writer of `spf up --tensorboard` (a bus subscriber, like the recorder)
    video           deterministic episodes rendered offscreen by MuJoCo into an MP4 with the return drawn on it
    cli             the `spf sweep | export | video | tensorboard-writer` commands

Recordings are read through `services.recording.reader` (open_recording, iter_messages), never parsed here.
"""
