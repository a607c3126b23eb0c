"""The job service around the core `hoi` library: gateway, stage workers, queue, storage, metrics.

Data flow: gateway (validates, stores the input in S3, records the job in Redis, queues the flow chunks)
-> flow workers (pair motions) -> masking workers (occlusion identification) -> inpainting workers (completion)
-> one reconstruction task (preview, manifest). Messages carry a job id and a chunk index; data lives in S3.
"""
