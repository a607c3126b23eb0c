"""The job service around the core `hoi` library: gateway, stage workers, queue, storage, metrics.

Data flow: gateway (validates, stores the input in S3, records the job in Redis, queues the flow chunks)
-> flow workers (pair motions) -> one memory task (the clip's shape memory) -> masking workers (occlusion
identification) -> inpainting workers (completion) -> one reconstruction task (the output's tars and preview, the
3D splat or avatar where the input allows, the manifest). Messages carry a job id and a chunk index; data lives in
S3. The README's "The job service" section draws it hop by hop.
"""
