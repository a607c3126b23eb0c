# Scrapes the gateway and every replica of every worker kind: Docker's DNS answers a service name with the address
# of each of its containers, so a scaled stage (--scale inpainting=4) is found without editing this file.
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: gateway
    static_configs: [{targets: ["gateway:8000"]}]
  - job_name: workers
    dns_sd_configs:
      - {names: [flow], type: A, port: 9100}
      - {names: [memory], type: A, port: 9100}
      - {names: [masking], type: A, port: 9100}
      - {names: [inpainting], type: A, port: 9100}
      - {names: [reconstruction], type: A, port: 9100}
