# Build the satellite index from your gallery, then serve it.
#   GALLERY=/path/to/orthomosaics docker compose -f docker/compose.yaml up
# The index job tiles every GeoTIFF in $GALLERY (140 m tiles every 70 m) with the checkpoint in the image;
# the api service starts once the job has completed successfully.
name: asa-geoloc

services:
  index:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: asa-geoloc
    command: >
      sh -c 'asa-index build --view satellite --out /indexes/satellite
      --checkpoint /app/weights/demo-synth.safetensors
      --geotiff /data/*.tif --tile-size-m 140 --stride-m 70'
    volumes:
      - indexes:/indexes
      - ${GALLERY:-./gallery}:/data:ro
    healthcheck:
      disable: true

  api:
    image: asa-geoloc
    depends_on:
      index:
        condition: service_completed_successfully
    environment:
      ASA_SATELLITE_INDEX: /indexes/satellite
      ASA_WORKERS: "1"
    ports:
      - "8000:8000"
    volumes:
      - indexes:/indexes:ro

volumes:
  indexes:
