# The codemerge HTTP API, v1. Kept in step with the router by the openapi tests
# (tests/it/openapi/); api/README.md says what they check and what this file must keep to.
openapi: 3.1.0
info:
  title: codemerge
  version: 1.0.0
  summary: Checkpoint store and model-merging server.
  description: >-
    A bank of (fingerprint, checkpoint) pairs per named codebook, ranked by ridge leverage score
    in fingerprint space and merged with sign-consistent, TIES or linear merges. The design rules
    of this file (plural nouns, `<verb>_<resource>` operation ids, one error shape) are in
    api/README.md; with this file, the README and docs/ are the contract. Every response carries
    an `X-Request-Id` header: the request's own when it is 1 to 128 characters of
    `[A-Za-z0-9._:-]`, else one the server made; the server's log lines for the request carry it.
  license:
    name: Apache-2.0
    identifier: Apache-2.0
servers:
  - url: http://127.0.0.1:7070
    description: >-
      The default listen address of `codemerge serve` (`--listen` / `CODEMERGE_LISTEN`).
security:
  - bearerAuth: []
tags:
  - name: health
    description: Liveness and Prometheus metrics.
  - name: codebooks
    description: Named, independently configured banks.
  - name: entries
    description: Stored (fingerprint, checkpoint) pairs, and a codebook's base checkpoint.
  - name: queries
    description: Leverage scores, selections and merged checkpoints.
paths:
  /healthz:
    get:
      operationId: get_health
      tags:
        - health
      summary: Liveness.
      description: Needs no token, whatever the server's token configuration.
      security: []
      x-codemerge-role: none
      responses:
        '200':
          description: The server is up.
          content:
            text/plain:
              schema:
                type: string
                const: "ok\n"
  /metrics:
    get:
      operationId: get_metrics
      tags:
        - health
      summary: Prometheus text metrics.
      description: >-
        `codemerge_http_requests_total` by method, route template and status;
        `codemerge_http_request_duration_seconds` (a histogram: `_bucket{le=...}`, `_sum`,
        `_count`) by method and route template, timed to the response headers;
        `codemerge_uploaded_bytes_total`, `codemerge_stored_bytes_total` and
        `codemerge_dedup_saved_bytes_total` for uploads; `codemerge_merged_bytes_total`,
        `codemerge_merge_seconds_total` and `codemerge_merges_total` for merges; and per codebook
        `codemerge_codebook_entries`, `codemerge_codebook_stored_bytes`,
        `codemerge_codebook_logical_bytes`, `codemerge_codebook_saved_bytes` and `codemerge_codebook_memory_bytes` (by `part`:
        fingerprints, engine, projection); `codemerge_merge_cache_hits_total` and
        `codemerge_merge_cache_misses_total` for the cache of recent merge outputs;
        `codemerge_trim_cuts_total` (by `way`: band, passes) for how `ties` trim cuts and SCE variance cuts were
        found; `codemerge_chunk_checks_total` (by `way`: blake3, crc32c) for the checks of chunks on read
        (see the README's decisions). Needs
        a token (any role) when tokens are configured.
      x-codemerge-role: reader
      responses:
        '200':
          description: Prometheus text exposition format 0.0.4.
          content:
            text/plain; version=0.0.4:
              schema:
                type: string
        '401':
          $ref: '#/components/responses/Unauthorized'
  /v1/codebooks:
    get:
      operationId: list_codebooks
      tags:
        - codebooks
      summary: List the codebooks.
      description: >-
        Every codebook, in name order. With tokens configured, only the codebooks the token's
        `codebooks` patterns allow are listed (the others are left out, not refused).
      x-codemerge-role: reader
      responses:
        '200':
          description: The codebooks.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/CodebookList'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    put:
      operationId: create_codebook
      tags:
        - codebooks
      summary: Create a codebook.
      description: >-
        Creates the codebook with the given configuration. Every field is optional; `preset`
        fills defaults first and explicit fields win. Sending the same configuration again
        answers 200 with the codebook; "same" compares the resolved configuration (defaults and
        preset applied), including `preset` itself. A different configuration answers 409 and
        changes nothing. An empty body is `{}`.
      x-codemerge-role: admin
      requestBody:
        required: false
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/CodebookConfigRequest'
            examples:
              worked_example:
                summary: The worked example of the README's walk with curl.
                value:
                  fingerprint_dim: 3
                  lambda: 0.5
              released:
                summary: The released code's settings, with 256-dimensional fingerprints.
                value:
                  preset: released
                  fingerprint_dim: 256
      responses:
        '201':
          description: Created.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Codebook'
        '200':
          description: The codebook already exists with this resolved configuration; nothing changed.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Codebook'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`: the name does not match `^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '409':
          $ref: '#/components/responses/Conflict'
          description: '`config_conflict`: the codebook exists with another configuration.'
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
          description: '`payload_too_large`: the body is over the server''s JSON body limit.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `invalid_config`: the body is not JSON, has an unknown field or a value out of
            range (fingerprint_dim, feature_dim, lambda, top_k, density, scale, capacity), or a
            gaussian projection would be larger than the server's limit.
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
    get:
      operationId: get_codebook
      tags:
        - codebooks
      summary: One codebook, its configuration and its stats.
      x-codemerge-role: reader
      responses:
        '200':
          description: The codebook.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Codebook'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`.'
        '503':
          $ref: '#/components/responses/Unavailable'
    delete:
      operationId: delete_codebook
      tags:
        - codebooks
      summary: Delete a codebook.
      description: >-
        Removes the codebook, its entries, its base and every chunk that no other codebook
        references, in one atomic commit.
      x-codemerge-role: admin
      responses:
        '204':
          description: Deleted.
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
  /v1/codebooks/{name}/base:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    put:
      operationId: put_base
      tags:
        - entries
      summary: Store or replace the base checkpoint.
      description: >-
        The body is the base checkpoint (the source model, needed by `ties`), a raw safetensors
        file, streamed; or, sent as `multipart/form-data`, a checkpoint directory's `checkpoint`
        and `file` parts as an entry upload takes them (a sharded checkpoint, its index and side
        files; `GET .../base/files` gives them back). The first checkpoint a codebook
        stores (this one or an entry's) fixes its schema; later ones must match it exactly. A
        new base replaces the previous one, whose chunks are freed if nothing else holds them.
      x-codemerge-role: writer
      requestBody:
        required: true
        content:
          application/octet-stream:
            schema:
              $ref: '#/components/schemas/Safetensors'
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/CheckpointDirectory'
            encoding:
              checkpoint:
                contentType: application/octet-stream
              file:
                contentType: application/octet-stream
      responses:
        '201':
          description: The codebook had no base; this one is stored.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/BaseStored'
        '200':
          description: The previous base is replaced.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/BaseStored'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: the body could not be read or ended early.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`.'
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
          description: '`payload_too_large`: the body is over the server''s upload limit.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `invalid_safetensors` (malformed or truncated file), `schema_mismatch` (names the
            first differing tensor), `non_finite_value` (NaN or infinity in a float tensor),
            `invalid_upload`.
        '429':
          $ref: '#/components/responses/TooManyUploads'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
    get:
      operationId: get_base
      tags:
        - entries
      summary: Download the base checkpoint.
      description: The stored base, byte for byte as it was uploaded.
      x-codemerge-role: reader
      responses:
        '200':
          $ref: '#/components/responses/SafetensorsFile'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `base_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/entries:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    post:
      operationId: create_entry
      tags:
        - entries
      summary: Add an entry.
      description: >-
        A multipart upload; parts may come in any order and each at most once, except
        `checkpoint` and `file`: a checkpoint directory as `save_pretrained` writes it (a
        sharded checkpoint, its `model.safetensors.index.json`, `config.json`, tokenizer files)
        is one entry, sent as one named `checkpoint` part per `.safetensors` file and one named
        `file` part per other file (see `EntryUpload`). The checkpoint
        streams to disk as it arrives; the entry (fingerprint, checkpoint, metadata, score
        state, evictions) commits atomically at the end, or nothing is stored. With `key`, the
        same key and the same content again answer 200 with the first entry (nothing new is
        stored, `stored_bytes` is 0 and `evicted` is empty); the same key with other content
        answers 409.
      x-codemerge-role: writer
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/EntryUpload'
            encoding:
              fingerprint:
                contentType: application/json, application/octet-stream
              features:
                contentType: application/json, application/octet-stream
              checkpoint:
                contentType: application/octet-stream
              file:
                contentType: application/octet-stream
              metadata:
                contentType: application/json
              parent:
                contentType: text/plain
              key:
                contentType: text/plain
      responses:
        '201':
          description: The entry is stored.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/EntryCreated'
              example:
                seq: 6
                created_at: '2025-01-31T12:00:00.000Z'
                metadata:
                  step: 120
                logical_bytes: 1048832
                stored_bytes: 4352
                evicted:
                  - 2
        '200':
          description: An idempotent replay; the first entry made with this `key`.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/EntryCreated'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: >-
            `invalid_name`, or `invalid_request`: the multipart body (or its boundary) could not
            be read, or it ended early.
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, or `base_not_found` (`parent` is `base` and the codebook has none).'
        '409':
          $ref: '#/components/responses/Conflict'
          description: >-
            `idempotency_conflict`: `key` was used for an entry with other content;
            `capacity_pinned`: the codebook is at its capacity and every entry is pinned, so
            none can be evicted.
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
          description: >-
            `payload_too_large`: the body is over the upload limit, a small part over the JSON
            limit, or `metadata` over 64 KiB.
        '415':
          $ref: '#/components/responses/UnsupportedMediaType'
          description: '`unsupported_media_type`: the body is not `multipart/form-data`.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `invalid_fingerprint` (wrong length, not numbers, f32 bytes not a multiple of 4),
            `non_finite_value` (NaN or infinity in the fingerprint, features or a float tensor),
            `invalid_safetensors`, `schema_mismatch` (names the first differing tensor),
            `invalid_upload` (a part missing, repeated or unknown; `features` on a codebook
            without `feature_dim`; metadata not a JSON object; an unknown `parent` seq; a bad
            `key`).
        '429':
          $ref: '#/components/responses/TooManyUploads'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
    get:
      operationId: list_entries
      tags:
        - entries
      summary: List entries, seq ascending, a page at a time.
      description: >-
        The entries with seq greater than `after`, at most `limit` of them. `next` is the seq
        to pass as `after` for the next page, or null on the last page. Other query parameters
        are ignored.
      x-codemerge-role: reader
      parameters:
        - name: after
          in: query
          description: Only entries with a larger seq.
          schema:
            type: integer
            format: int64
            minimum: 0
            default: 0
        - name: limit
          in: query
          description: Page size.
          schema:
            type: integer
            minimum: 1
            maximum: 1000
            default: 100
      responses:
        '200':
          description: A page of entries.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/EntryList'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: '`invalid_parameter`: `after` or `limit` is not a non-negative integer, or `limit` is outside 1..1000.'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/entries/{seq}:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
      - $ref: '#/components/parameters/Seq'
    get:
      operationId: get_entry
      tags:
        - entries
      summary: One entry.
      x-codemerge-role: reader
      responses:
        '200':
          description: The entry.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Entry'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`.'
        '503':
          $ref: '#/components/responses/Unavailable'
    patch:
      operationId: patch_entry
      tags:
        - entries
      summary: Pin or unpin an entry.
      description: >-
        A pinned entry is never evicted: when the codebook is at its `capacity`, eviction takes
        the next candidate (the next oldest, or the next lowest leverage) instead, and an
        upload that would need an eviction while every entry is pinned answers 409
        `capacity_pinned` and stores nothing. A pinned entry can still be deleted. Setting the
        value it already has changes nothing and answers the entry.
      x-codemerge-role: writer
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/EntryPatch'
      responses:
        '200':
          description: The entry, as it is now.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Entry'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`.'
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `invalid_parameter`: the body is not JSON, lacks `pinned`, has an unknown field, or
            `pinned` is not a boolean.
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
    delete:
      operationId: delete_entry
      tags:
        - entries
      summary: Delete an entry.
      description: >-
        Removes the entry, its fingerprint and its score state, and frees the chunks nothing
        else references. Its seq is never reused.
      x-codemerge-role: writer
      responses:
        '204':
          description: Deleted.
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
  /v1/codebooks/{name}/entries/{seq}/checkpoint:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
      - $ref: '#/components/parameters/Seq'
    get:
      operationId: get_checkpoint
      tags:
        - entries
      summary: Download an entry's checkpoint.
      description: >-
        The stored checkpoint as safetensors. A full upload comes back byte for byte; one
        uploaded with `parent` comes back complete (inherited tensors included), with a header
        the server wrote. A sharded checkpoint comes back as one file of all its shards'
        tensors, in shard order, with a header the server wrote (the first shard's
        `__metadata__` kept); `GET .../files` gives back the shards themselves.
      x-codemerge-role: reader
      responses:
        '200':
          $ref: '#/components/responses/SafetensorsFile'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/entries/{seq}/fingerprint:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
      - $ref: '#/components/parameters/Seq'
    get:
      operationId: get_fingerprint
      tags:
        - entries
      summary: An entry's fingerprint.
      description: >-
        The stored fingerprint (f32 values; for an upload with `features`, the projection the
        server computed).
      x-codemerge-role: reader
      responses:
        '200':
          description: The fingerprint.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Fingerprint'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`.'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/leverage:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    get:
      operationId: get_leverage
      tags:
        - queries
      summary: Ridge leverage scores of every entry, and the top k.
      description: >-
        Scores of all n entries in seq order, and the leverage selection of the top k in
        selection order (highest score first; equal scores, larger seq first) with the
        codebook's `weights` kind. `lambda`, `normalization` and `center` override the
        codebook's values for this request only; the response says which values were used.
        `k` changes how many are selected, never the c of `normalization=top_k`. Other query
        parameters are ignored.
      x-codemerge-role: reader
      parameters:
        - $ref: '#/components/parameters/K'
        - $ref: '#/components/parameters/Lambda'
        - $ref: '#/components/parameters/Normalization'
        - $ref: '#/components/parameters/Center'
      responses:
        '200':
          description: The scores.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LeverageReport'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: '`invalid_parameter`: a value that does not parse, `k` = 0, `lambda` <= 0.'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/select:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    post:
      operationId: select_entries
      tags:
        - queries
      summary: Select entries and their weights.
      description: >-
        Runs a selection strategy and returns the selected entries in selection order. Changes
        nothing, so a reader token may call it. An empty body is `{}` (the codebook's leverage
        top_k).
      x-codemerge-role: reader
      requestBody:
        required: false
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SelectRequest'
            examples:
              leverage:
                value:
                  k: 3
              explicit:
                value:
                  strategy: explicit
                  seqs:
                    - 2
                    - 4
                  weights:
                    - 1
                    - 3
      responses:
        '200':
          description: The selection.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Selection'
              example:
                selected:
                  - seq: 5
                    score: 2.840213
                    weight: 0.396799
                  - seq: 1
                    score: 2.285206
                    weight: 0.31926
                  - seq: 3
                    score: 2.032392
                    weight: 0.28394
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, or `entry_not_found` (a seq of `seqs`).'
        '409':
          $ref: '#/components/responses/Conflict'
          description: '`codebook_empty`: the codebook has no entries.'
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
          description: '`payload_too_large`: the body is over the server''s JSON body limit.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `unsupported_strategy`; `invalid_parameter` (body not JSON or with an unknown field,
            `k` = 0, `lambda` <= 0, `seqs` or a weight list without strategy `explicit`, an empty
            or repeated `seqs`, a weight count that differs from `seqs`, negative or all-zero
            weights).
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/merge:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    post:
      operationId: merge_entries
      tags:
        - queries
      summary: Merge a selection into one checkpoint, streamed.
      description: >-
        Selects as `select` does, then streams the merged checkpoint as safetensors with an
        exact Content-Length. Float tensors (F64, F32, F16, BF16) are merged; tensors of any
        other dtype are copied from the first selected checkpoint and listed in
        `codemerge.copied`. The output's `__metadata__` is the first selected checkpoint's
        (e.g. `format: pt`, which transformers checks; carried when that checkpoint's header is
        at most 1 MiB and its `__metadata__` at most 64 KiB), less its `codemerge.*` keys, plus
        `codemerge.method`, `codemerge.selected` (a JSON list of seqs in selection order),
        `codemerge.weights` (a JSON list), `codemerge.copied` (a JSON list of tensor names) and
        the parameters that decided the result, each JSON text: `codemerge.renormalize` for
        `sign_consistent`; `codemerge.renormalize`, `codemerge.density` and `codemerge.scale`
        for `ties`, and `codemerge.trim` when it trims (density < 1); `codemerge.normalize`
        and `codemerge.scale` for the task-vector methods, with `codemerge.density` and
        `codemerge.rescale` for the DARE methods, `codemerge.density` and `codemerge.gamma`
        for breadcrumbs, `codemerge.density`, `codemerge.epsilon` and `codemerge.rescale` for
        DELLA, and `codemerge.seed` and `codemerge.mask` (`dare-mask/1` or `della-mask/1`,
        the mask's version) when DARE or DELLA drops anything (density < 1); for the geometric
        methods `codemerge.t` (`slerp`), `codemerge.use_base` and `codemerge.nuslerp_flatten`
        (`nuslerp`; and `codemerge.nuslerp_row_wise` when it is true), `codemerge.use_base` and `codemerge.normalize` (`multislerp`),
        `codemerge.max_iter` and `codemerge.tol` (`karcher`), `codemerge.filter_wise`
        (`model_stock`); `codemerge.select_topk` for `sce` (whose `codemerge.weights` are
        the selection's, which SCE does not use). A failure after the headers are sent
        cuts the body short (the client sees fewer bytes than Content-Length). Changes
        nothing, so a reader token may call it.
      x-codemerge-role: reader
      requestBody:
        required: false
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/MergeRequest'
            examples:
              ties:
                value:
                  strategy: explicit
                  seqs:
                    - 1
                    - 2
                    - 3
                  weights:
                    - 5
                    - 3
                    - 2
                  method: ties
                  density: 0.5
              dare_ties:
                value:
                  strategy: explicit
                  seqs:
                    - 1
                    - 2
                    - 3
                  weights:
                    - 1
                    - 0.6
                    - 0.4
                  method: dare_ties
                  density: 0.3
                  seed: 7
              slerp:
                value:
                  strategy: explicit
                  seqs:
                    - 3
                  method: slerp
                  t: 0.5
              model_stock:
                value:
                  strategy: explicit
                  seqs:
                    - 1
                    - 2
                    - 3
                  method: model_stock
              sce:
                value:
                  strategy: explicit
                  seqs:
                    - 1
                    - 2
                    - 3
                  method: sce
                  select_topk: 0.5
      responses:
        '200':
          $ref: '#/components/responses/MergedFile'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, or `entry_not_found` (a seq of `seqs`).'
        '409':
          $ref: '#/components/responses/Conflict'
          description: '`codebook_empty`: the codebook has no entries.'
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
          description: '`payload_too_large`: the body is over the server''s JSON body limit.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `unsupported_strategy`, `unsupported_method`, `base_required` (`ties`,
            or a task-vector method on a codebook without a base),
            `invalid_parameter` (as for select, and `density` outside (0, 1], a non-finite
            `scale`, `gamma` outside [0, 1], an `epsilon` below 0 or putting density ±
            epsilon outside (0, 1) (DELLA with density < 1), a tensor too large for DELLA's
            ranks (a slab of dims 1.. over 262,144 elements), `tensors` matching no tensor, a
            parameter the method does not have: `renormalize` with the task-vector methods,
            `normalize` with the others, `rescale` with any but the DARE and DELLA methods,
            `gamma` with any but breadcrumbs, `epsilon` with any but DELLA, `trim` with any
            but `ties`; for the geometric methods, any parameter but their own: `t` for
            `slerp`, `use_base`, `nuslerp_flatten` and `nuslerp_row_wise` for `nuslerp`, `use_base` and
            `normalize` for `multislerp`, `max_iter` and `tol` for `karcher`, `filter_wise`
            for `model_stock`), `t` missing or outside [0, 1], `max_iter` outside 1..=10000,
            `tol` not > 0, `nuslerp_row_wise: true` without `nuslerp_flatten: false`,
            `filter_wise: true` or `nuslerp_flatten: false` on a tensor with more than 2^21 row
            sums (K(K + 1)/2 per row; per column with `nuslerp_row_wise`),
            and a selection with the wrong number of entries (`slerp` takes 1, `nuslerp` 2,
            `model_stock` 2 to 32, `multislerp` and `karcher` at most 32); for `sce`, any
            parameter but `select_topk`, `select_topk` outside (0, 1], an explicit `weights`
            list, and `select_topk` with any other method). `base_required` also for `slerp`,
            `model_stock`, `sce`, and `nuslerp` or `multislerp` with `use_base`.
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/merged:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    get:
      operationId: get_merged
      tags:
        - queries
      summary: The same merge, from query parameters.
      description: >-
        `POST .../merge` for `curl -o merged.safetensors`: the fields of MergeRequest as query
        parameters, lists comma-separated. Write `kmeans++` as `kmeanspp` or `kmeans%2B%2B`
        (a literal `kmeans++` arrives as `kmeans  ` and is accepted too). Unknown query
        parameters are refused.
      x-codemerge-role: reader
      parameters:
        - name: strategy
          in: query
          schema:
            $ref: '#/components/schemas/Strategy'
        - $ref: '#/components/parameters/K'
        - name: seed
          in: query
          description: Seed of `random` and `kmeans++`, and of the DARE masks.
          schema:
            type: integer
            format: int64
            minimum: 0
            default: 0
        - name: seqs
          in: query
          description: Strategy `explicit`; comma-separated seqs, e.g. `1,2,3`.
          style: form
          explode: false
          schema:
            type: array
            items:
              type: integer
              format: int64
              minimum: 0
        - name: weights
          in: query
          description: >-
            `leverage` or `uniform` (strategy `leverage`), or comma-separated numbers, one per
            seq (strategy `explicit`), e.g. `5,3,2`.
          schema:
            type: string
            examples:
              - uniform
              - 5,3,2
        - $ref: '#/components/parameters/Lambda'
        - $ref: '#/components/parameters/Normalization'
        - $ref: '#/components/parameters/Center'
        - name: method
          in: query
          schema:
            $ref: '#/components/schemas/Method'
        - name: renormalize
          in: query
          schema:
            type: boolean
        - name: normalize
          in: query
          description: As in MergeRequest.
          schema:
            type: boolean
        - name: density
          in: query
          schema:
            type: number
            exclusiveMinimum: 0
            maximum: 1
        - name: rescale
          in: query
          description: As in MergeRequest.
          schema:
            type: boolean
        - name: gamma
          in: query
          description: As in MergeRequest.
          schema:
            type: number
            minimum: 0
            maximum: 1
        - name: epsilon
          in: query
          description: As in MergeRequest.
          schema:
            type: number
            minimum: 0
        - name: scale
          in: query
          schema:
            type: number
        - name: trim
          in: query
          description: As in MergeRequest.
          schema:
            type: string
            enum: [tensor, model]
        - name: tensors
          in: query
          description: Comma-separated glob patterns (`*`, `?`) of the tensors to output.
          style: form
          explode: false
          schema:
            type: array
            items:
              type: string
        - name: t
          in: query
          description: As in MergeRequest.
          schema:
            type: number
            minimum: 0
            maximum: 1
        - name: use_base
          in: query
          description: As in MergeRequest.
          schema:
            type: boolean
        - name: max_iter
          in: query
          description: As in MergeRequest.
          schema:
            type: integer
            minimum: 1
            maximum: 10000
        - name: tol
          in: query
          description: As in MergeRequest.
          schema:
            type: number
            exclusiveMinimum: 0
        - name: filter_wise
          in: query
          description: As in MergeRequest.
          schema:
            type: boolean
        - name: nuslerp_flatten
          in: query
          description: As in MergeRequest.
          schema:
            type: boolean
        - name: nuslerp_row_wise
          in: query
          description: As in MergeRequest.
          schema:
            type: boolean
        - name: select_topk
          in: query
          description: As in MergeRequest.
          schema:
            type: number
            exclusiveMinimum: 0
            maximum: 1
      responses:
        '200':
          $ref: '#/components/responses/MergedFile'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, or `entry_not_found` (a seq of `seqs`).'
        '409':
          $ref: '#/components/responses/Conflict'
          description: '`codebook_empty`: the codebook has no entries.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            As for `POST .../merge`, and `invalid_parameter` for an unknown query parameter or
            a value that does not parse.
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/entries/{seq}/files:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
      - $ref: '#/components/parameters/Seq'
    get:
      operationId: list_entry_files
      tags:
        - entries
      summary: The files an entry's checkpoint was uploaded as.
      description: >-
        Its shards (`kind: safetensors`) in upload order, then its other files (`kind: file`:
        an index, `config.json`, tokenizer files). A checkpoint uploaded as one unnamed file is
        one `model.safetensors`.
      x-codemerge-role: reader
      responses:
        '200':
          description: The files.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/FileList'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/entries/{seq}/files/{file}:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
      - $ref: '#/components/parameters/Seq'
      - $ref: '#/components/parameters/FileName'
    get:
      operationId: get_entry_file
      tags:
        - entries
      summary: One file of an entry's checkpoint, byte for byte as uploaded.
      x-codemerge-role: reader
      responses:
        '200':
          $ref: '#/components/responses/StoredFile'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: `seq` is not a non-negative integer.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `entry_not_found`, `file_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/base/files:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    get:
      operationId: list_base_files
      tags:
        - entries
      summary: The files the base checkpoint was uploaded as.
      description: As for an entry (`GET .../entries/{seq}/files`).
      x-codemerge-role: reader
      responses:
        '200':
          description: The files.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/FileList'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `base_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/base/files/{file}:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
      - $ref: '#/components/parameters/FileName'
    get:
      operationId: get_base_file
      tags:
        - entries
      summary: One file of the base checkpoint, byte for byte as uploaded.
      x-codemerge-role: reader
      responses:
        '200':
          $ref: '#/components/responses/StoredFile'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`, `base_not_found`, `file_not_found`.'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
  /v1/codebooks/{name}/archive:
    parameters:
      - $ref: '#/components/parameters/CodebookName'
    get:
      operationId: get_archive
      tags:
        - codebooks
      summary: Download the whole codebook as one archive.
      description: >-
        A POSIX tar of the codebook's newest state, streamed: `codebook.json` (format, version,
        config, creation time, next seq, whether a base follows, the number of entries, the
        schema once a checkpoint fixed it, even if that checkpoint is gone, and `base_files`
        when the base is a checkpoint directory), then `base.safetensors` when there is a
        base, then for each entry in ascending seq `entries/{seq}/entry.json` (seq,
        created_at, metadata, pinned, and `files` when its checkpoint is a directory),
        `entries/{seq}/fingerprint.f32` (little-endian f32) and
        `entries/{seq}/checkpoint.safetensors` (byte for byte as uploaded). A checkpoint
        uploaded as a directory (shards, index, side files) is instead one member per file,
        byte for byte, named by its file name: `base/{file}` or `entries/{seq}/files/{file}`,
        the shards first, then the side files, each in upload order, as `base_files` / `files`
        list them (`{"shards": [...], "side": [...]}`, which says which files are shards).
        The descriptor says version 2 when the archive holds such a directory and version 1
        otherwise, which is then byte for byte what servers before directories wrote and
        read; this server reads both. Every member has mode 0644, owner 0 and time 0, so the
        same state always gives the same bytes. The state is one snapshot, held whole while it
        streams; uploads go on meanwhile. Idempotency keys and the merge cache are not in it.
      x-codemerge-role: reader
      responses:
        '200':
          description: The archive, streamed.
          headers:
            X-Request-Id:
              $ref: '#/components/headers/XRequestId'
            Content-Length:
              $ref: '#/components/headers/ContentLength'
            Content-Disposition:
              $ref: '#/components/headers/ContentDisposition'
          content:
            application/x-tar:
              schema:
                $ref: '#/components/schemas/Archive'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '404':
          $ref: '#/components/responses/NotFound'
          description: '`codebook_not_found`.'
        '409':
          $ref: '#/components/responses/Conflict'
          description: >-
            `not_archivable`: a member name would be over 1024 bytes (uploads keep file
            names to 255, so no stored codebook has one; names over 100 bytes go in pax
            extended headers).
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
    put:
      operationId: put_archive
      tags:
        - codebooks
      summary: Create a codebook from an archive.
      description: >-
        The body is an archive as `GET .../archive` writes it (from this server or another,
        whatever its storage engines), streamed; its content type is not looked at. It creates
        codebook `{name}` with the archive's config, creation time and next seq, its base, and
        its entries with their seqs, records, fingerprints and byte-identical checkpoints; the
        scores follow from the fingerprints. Members are checked as they arrive and must come in
        the layout's order; the codebook is created in one commit at the end, so an archive
        that is cut short, corrupted or refused creates nothing. A checkpoint directory's files
        must come exactly as its listing says and are checked as a multipart upload of the
        directory is (file names, each file once, one index mapping exactly the shards'
        tensors, side files of at most 64 MiB and 256 MiB in all); a broken rule is
        `invalid_archive`. Each checkpoint (a directory: all its files) is held to the upload
        limit; the archive as a whole is not. Needs the admin role, as creating a codebook
        does.
      x-codemerge-role: admin
      requestBody:
        required: true
        content:
          application/octet-stream:
            schema:
              $ref: '#/components/schemas/Archive'
      responses:
        '201':
          description: The codebook is created.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ArchiveImported'
        '400':
          $ref: '#/components/responses/BadRequest'
          description: '`invalid_name`, or `invalid_request`: the body could not be read or ended early.'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Forbidden'
        '409':
          $ref: '#/components/responses/Conflict'
          description: '`codebook_exists`: a codebook of that name exists; nothing was imported.'
        '413':
          $ref: '#/components/responses/PayloadTooLarge'
          description: '`payload_too_large`: a checkpoint in the archive is over the server''s upload limit, or an entry''s metadata far over its limit.'
        '422':
          $ref: '#/components/responses/Unprocessable'
          description: >-
            `invalid_archive` (not a tar, cut short, corrupted, a member out of the layout's
            order or of the wrong size, a seq twice, counts that disagree, a next seq below 1
            or above 2^62, a checkpoint directory whose files break an upload's rules or its
            listing), `invalid_config`,
            `invalid_safetensors`, `schema_mismatch`, `non_finite_value`, `invalid_upload`
            (metadata that is not an object).
        '429':
          $ref: '#/components/responses/TooManyUploads'
        '500':
          $ref: '#/components/responses/Internal'
        '503':
          $ref: '#/components/responses/Unavailable'
        '507':
          $ref: '#/components/responses/InsufficientStorage'
components:
  securitySchemes:
    bearerAuth:
      type: http
      scheme: bearer
      description: >-
        Tokens come from `--tokens FILE` (`CODEMERGE_TOKENS_FILE`), a JSON list such as
        `[{"token": "s3cret", "role": "writer", "codebooks": ["fleet-a-*"]}]`. Roles: `admin`
        (everything, including creating and deleting codebooks), `writer` (entries, base,
        select, merge and all reads), `reader` (GET, select and merge). `codebooks` holds glob
        patterns of the names a token may touch (default `["*"]`). Each operation names the
        least role it needs in `x-codemerge-role`. A missing or unknown token answers 401
        `unauthorized`; a known token outside its role or patterns answers 403 `forbidden`.
        `/healthz` needs no token. Without configured tokens every request passes, and the
        server then listens only on a loopback address: it refuses to start on any other
        address unless told `--insecure`.
  parameters:
    CodebookName:
      name: name
      in: path
      required: true
      description: The codebook's name.
      schema:
        type: string
        pattern: '^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$'
    FileName:
      name: file
      in: path
      required: true
      description: A file name as `GET .../files` lists it.
      schema:
        type: string
        pattern: '^[A-Za-z0-9_-][A-Za-z0-9._-]{0,254}$'
    Seq:
      name: seq
      in: path
      required: true
      description: >-
        An entry's seq: starts at 1, grows by one per entry, never reused. A value that is not
        a non-negative integer answers 400 `invalid_request`; 0 answers 404 `entry_not_found`.
      schema:
        type: integer
        format: int64
        minimum: 1
    K:
      name: k
      in: query
      description: How many entries to select; default the codebook's `top_k`. If n <= k, all are.
      schema:
        type: integer
        minimum: 1
    Lambda:
      name: lambda
      in: query
      description: Ridge parameter for this request; default the codebook's `lambda`.
      schema:
        type: number
        exclusiveMinimum: 0
    Normalization:
      name: normalization
      in: query
      description: For this request; default the codebook's `normalization`.
      schema:
        $ref: '#/components/schemas/Normalization'
    Center:
      name: center
      in: query
      description: For this request; default the codebook's `center`. Also accepts `1` and `0`.
      schema:
        type: boolean
  headers:
    XRequestId:
      description: >-
        The request's id: the request's own `X-Request-Id` when it is 1 to 128 characters of
        `[A-Za-z0-9._:-]`, else 32 hex digits the server made. Quote it when reporting a problem;
        the server's log lines for the request carry it as `request_id`.
      required: true
      schema:
        type: string
        pattern: '^[A-Za-z0-9._:-]{1,128}$'
    ContentLength:
      description: The exact length of the file in bytes.
      required: true
      schema:
        type: integer
        minimum: 8
    ContentDisposition:
      description: '`attachment; filename="..."` (`base.safetensors`, `entry-<seq>.safetensors`, `merged.safetensors`).'
      required: true
      schema:
        type: string
    XCodemergeSelected:
      description: The selected seqs in selection order, comma-separated, e.g. `5,1,3`.
      required: true
      schema:
        type: string
        pattern: '^[0-9]+(,[0-9]+)*$'
    XCodemergeWeights:
      description: >-
        Their weights in the same order, comma-separated, each the shortest decimal that reads
        back as the same f64, e.g. `0.5,0.3,0.2`.
      required: true
      schema:
        type: string
    XCodemergeMethod:
      description: The merge method used.
      required: true
      schema:
        $ref: '#/components/schemas/Method'
  responses:
    StoredFile:
      description: A stored file, streamed.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
        Content-Length:
          $ref: '#/components/headers/ContentLength'
        Content-Disposition:
          $ref: '#/components/headers/ContentDisposition'
      content:
        application/octet-stream:
          schema:
            type: string
            format: binary
    SafetensorsFile:
      description: A safetensors file, streamed.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
        Content-Length:
          $ref: '#/components/headers/ContentLength'
        Content-Disposition:
          $ref: '#/components/headers/ContentDisposition'
      content:
        application/octet-stream:
          schema:
            $ref: '#/components/schemas/Safetensors'
    MergedFile:
      description: >-
        The merged checkpoint, a safetensors file streamed with an exact Content-Length; the
        selection is echoed in the X-Codemerge-* headers and in the file's `__metadata__`.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
        Content-Length:
          $ref: '#/components/headers/ContentLength'
        Content-Disposition:
          $ref: '#/components/headers/ContentDisposition'
        X-Codemerge-Selected:
          $ref: '#/components/headers/XCodemergeSelected'
        X-Codemerge-Weights:
          $ref: '#/components/headers/XCodemergeWeights'
        X-Codemerge-Method:
          $ref: '#/components/headers/XCodemergeMethod'
      content:
        application/octet-stream:
          schema:
            $ref: '#/components/schemas/Safetensors'
    BadRequest:
      description: '`invalid_name` or `invalid_request`.'
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    Unauthorized:
      description: '`unauthorized`: tokens are configured and the request has no known `Authorization: Bearer` token.'
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    Forbidden:
      description: '`forbidden`: the token''s role or codebook patterns do not allow this.'
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    NotFound:
      description: The codebook, entry or base does not exist.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    Conflict:
      description: The request conflicts with the stored state.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    PayloadTooLarge:
      description: '`payload_too_large`: the body is over the configured limit.'
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    UnsupportedMediaType:
      description: '`unsupported_media_type`: the body is not of the media type the operation takes.'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    Unprocessable:
      description: The request is well formed but its content is not acceptable.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    Internal:
      description: >-
        `internal`, or `data_corrupted` (a stored chunk failed its integrity check). Details are
        in the server log, never in the response.
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    InsufficientStorage:
      description: '`insufficient_storage`: the disk is full; nothing was stored.'
      headers:
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    Unavailable:
      description: >-
        `chunks_unavailable`: the server cannot reach its chunk store (with `--chunks
        s3://...`, the object store is down or refusing); `metadata_unavailable`: it cannot
        reach its metadata database (with `--metadata postgres://...`). Nothing was stored,
        except when the database went away during the commit itself (the message says so):
        then the change may have been stored, so retry uploads with the same idempotency key.
        Retry after the `Retry-After` seconds: service resumes by itself when the store is
        back. Reads answer `metadata_unavailable` too on a server whose chunks are in a bucket
        (other replicas may share the database, so without it a server cannot know its copy of
        the codebook is current), and on any server for a codebook whose last commit's outcome
        is unknown, until the database can be read again.
      headers:
        Retry-After:
          description: Seconds to wait before retrying.
          schema:
            type: integer
        X-Request-Id:
          $ref: '#/components/headers/XRequestId'
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
    TooManyUploads:
      description: >-
        `too_many_uploads`: the server is already receiving `--max-concurrent-uploads` uploads
        (default 16); nothing was read or stored. Retry after the `Retry-After` seconds.
      headers:
        Retry-After:
          description: Seconds to wait before retrying.
          schema:
            type: integer
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Error'
  schemas:
    Error:
      description: The one error body of the API, for every 4xx and 5xx the server itself writes.
      type: object
      required:
        - error
      additionalProperties: false
      properties:
        error:
          type: object
          required:
            - code
            - message
          additionalProperties: false
          properties:
            code:
              $ref: '#/components/schemas/ErrorCode'
            message:
              type: string
              description: A sentence a person can act on.
      example:
        error:
          code: codebook_not_found
          message: codebook `fleet-a-7` does not exist
    ErrorCode:
      description: >-
        Every error code, stable; `x-codemerge-status` gives the status each one comes with.
        `not_found` is the answer to a path that is no route; `method_not_allowed` to a method
        a path does not have (with an `Allow` header listing those it has).
      type: string
      enum:
        - invalid_request
        - invalid_name
        - unauthorized
        - forbidden
        - not_found
        - method_not_allowed
        - codebook_not_found
        - entry_not_found
        - base_not_found
        - file_not_found
        - not_archivable
        - config_conflict
        - codebook_empty
        - idempotency_conflict
        - capacity_pinned
        - request_timeout
        - payload_too_large
        - unsupported_media_type
        - invalid_config
        - invalid_safetensors
        - schema_mismatch
        - invalid_fingerprint
        - non_finite_value
        - invalid_upload
        - invalid_archive
        - codebook_exists
        - invalid_parameter
        - unsupported_strategy
        - unsupported_method
        - base_required
        - internal
        - data_corrupted
        - insufficient_storage
        - chunks_unavailable
        - metadata_unavailable
        - too_many_uploads
      x-codemerge-status:
        invalid_request: 400
        invalid_name: 400
        unauthorized: 401
        forbidden: 403
        not_found: 404
        method_not_allowed: 405
        codebook_not_found: 404
        entry_not_found: 404
        base_not_found: 404
        file_not_found: 404
        not_archivable: 409
        config_conflict: 409
        codebook_empty: 409
        idempotency_conflict: 409
        capacity_pinned: 409
        request_timeout: 408
        payload_too_large: 413
        unsupported_media_type: 415
        invalid_config: 422
        invalid_safetensors: 422
        schema_mismatch: 422
        invalid_fingerprint: 422
        non_finite_value: 422
        invalid_upload: 422
        invalid_archive: 422
        codebook_exists: 409
        invalid_parameter: 422
        unsupported_strategy: 422
        unsupported_method: 422
        base_required: 422
        internal: 500
        data_corrupted: 500
        insufficient_storage: 507
        chunks_unavailable: 503
        metadata_unavailable: 503
        too_many_uploads: 429
    Safetensors:
      description: >-
        A safetensors file: an 8-byte little-endian header length, a JSON header, then the
        tensor bytes, contiguous from offset 0.
      type: string
      contentMediaType: application/octet-stream
    Preset:
      description: >-
        Fills defaults at creation (explicit fields win). `paper`: normalization rows, center
        false, lambda 1e-3, top_k 5, weights leverage, method sign_consistent, renormalize
        false. `released`: normalization rows, center true, lambda 1e-3, top_k 5, weights
        uniform, method ties, density 0.9, scale 0.85, renormalize true.
      type: string
      enum:
        - paper
        - released
    Projection:
      description: >-
        How features become fingerprints: `gaussian` (entries i.i.d. N(0, 1/d')) or `srht`
        (subsampled randomized Hadamard transform).
      type: string
      enum:
        - gaussian
        - srht
    Normalization:
      description: '`rows`: c = n, the scored rows. `top_k`: c = the codebook''s `top_k`.'
      type: string
      enum:
        - rows
        - top_k
    WeightsKind:
      description: '`leverage`: w_i = s_i / sum of the selected s, each rounded to 40 significant bits and the weights then scaled to sum to 1 (so that servers whose scores agree to the last few bits give the same weights). `uniform`: 1/k.'
      type: string
      enum:
        - leverage
        - uniform
    Method:
      description: >-
        `sign_consistent` (the paper), `ties` (TIES-merging with mergekit's semantics; needs a
        base), `linear`, and mergekit's task-vector family, each on deltas against the base
        (README.md, "Merge methods"): `task_arithmetic` (base + scale times the weighted sum
        of the deltas), `dare_linear` (the same after DARE's random drop and rescaling),
        `dare_ties` (DARE's drop, then TIES's sign election and disjoint sum),
        `breadcrumbs` (Model Breadcrumbs: each delta's `gamma` share of largest magnitudes
        dropped, the `density` share below them kept, then task arithmetic),
        `breadcrumbs_ties` (the same cuts, then TIES's election), `della` (DELLA: a drop by
        magnitude rank with chances density ± epsilon, rescaled, then TIES's election),
        `della_linear` (DELLA's drop, then task arithmetic); and mergekit's
        geometric merges: `slerp` (the base and one entry), `nuslerp` (two entries, or their
        deltas), `multislerp` (K entries on the hypersphere), `karcher` (the Karcher mean of
        K entries), `model_stock` (the base and K >= 2 entries); and `sce` (mergekit's SCE on
        deltas: the `select_topk` share of elements of largest variance across the inputs,
        weights from each input's squared deltas, TIES's sign election, the weighted mean of
        the agreeing deltas added to the base).
      type: string
      enum:
        - sign_consistent
        - ties
        - linear
        - task_arithmetic
        - dare_linear
        - dare_ties
        - breadcrumbs
        - breadcrumbs_ties
        - della
        - della_linear
        - slerp
        - nuslerp
        - multislerp
        - karcher
        - model_stock
        - sce
    Strategy:
      description: >-
        `leverage` (highest scores; score and weights as the codebook's or request's
        `weights`), `recent` (largest seqs, newest first), `random` and `kmeans++` (with the
        request's `seed`), `explicit` (the request's `seqs`). All but `leverage` and an
        `explicit` weight list give uniform weights. `kmeanspp` is another spelling of
        `kmeans++`.
      type: string
      default: leverage
      enum:
        - leverage
        - recent
        - random
        - kmeans++
        - kmeanspp
        - explicit
    Eviction:
      description: >-
        Which entry goes when an insert exceeds `capacity`: `lowest_leverage` (the smallest
        score after the insert, never the new entry) or `oldest` (the smallest seq).
      type: string
      enum:
        - lowest_leverage
        - oldest
    CodebookConfigRequest:
      description: The body of `PUT /v1/codebooks/{name}`. Every field is optional; unknown fields are refused.
      type: object
      additionalProperties: false
      properties:
        preset:
          $ref: '#/components/schemas/Preset'
        fingerprint_dim:
          description: d', the length of every fingerprint.
          type: integer
          minimum: 1
          maximum: 16384
          default: 1024
        feature_dim:
          description: >-
            d, the length of raw features; when set, uploads may send `features` and the server
            projects them. Default none.
          type: integer
          minimum: 1
          maximum: 67108864
        projection:
          allOf:
            - $ref: '#/components/schemas/Projection'
          default: srht
        seed:
          description: Seed of the projection; the same seed gives the same projection forever.
          type: integer
          format: int64
          minimum: 0
          default: 0
        lambda:
          description: Ridge parameter.
          type: number
          exclusiveMinimum: 0
          default: 0.001
        normalization:
          allOf:
            - $ref: '#/components/schemas/Normalization'
          default: rows
        center:
          description: Subtract the mean fingerprint of the scored rows first (released preset true).
          type: boolean
          default: false
        top_k:
          description: Default k of selections, and the c of `normalization` top_k.
          type: integer
          minimum: 1
          default: 5
        weights:
          allOf:
            - $ref: '#/components/schemas/WeightsKind'
          description: Weights of leverage selections (released preset uniform).
          default: leverage
        method:
          allOf:
            - $ref: '#/components/schemas/Method'
          description: Default merge method (released preset ties).
          default: sign_consistent
        renormalize:
          description: >-
            Default `renormalize` of merges with the codebook's own `method`. A request for
            another method, and any request when neither the codebook nor its preset says, gets
            the method's default: true for `ties`, false otherwise.
          type: boolean
        density:
          description: Default `density` of merges (`ties`, `dare_linear`, `dare_ties`; released preset 0.9).
          type: number
          exclusiveMinimum: 0
          maximum: 1
          default: 1
        scale:
          description: Default `scale` of merges on deltas (released preset 0.85).
          type: number
          default: 1
        capacity:
          description: Most entries the codebook keeps; default no bound.
          type: integer
          format: int64
          minimum: 1
        eviction:
          allOf:
            - $ref: '#/components/schemas/Eviction'
          default: lowest_leverage
    CodebookConfig:
      description: The stored, fully resolved configuration; every field is present.
      type: object
      additionalProperties: false
      required:
        - preset
        - fingerprint_dim
        - feature_dim
        - projection
        - projection_version
        - seed
        - lambda
        - normalization
        - center
        - top_k
        - weights
        - method
        - renormalize
        - density
        - scale
        - capacity
        - eviction
      properties:
        preset:
          oneOf:
            - $ref: '#/components/schemas/Preset'
            - type: 'null'
        fingerprint_dim:
          type: integer
          minimum: 1
        feature_dim:
          type:
            - integer
            - 'null'
          minimum: 1
        projection:
          $ref: '#/components/schemas/Projection'
        projection_version:
          description: Version of the projection algorithm, stored with the codebook.
          type: integer
          minimum: 1
        seed:
          type: integer
          format: int64
          minimum: 0
        lambda:
          type: number
          exclusiveMinimum: 0
        normalization:
          $ref: '#/components/schemas/Normalization'
        center:
          type: boolean
        top_k:
          type: integer
          minimum: 1
        weights:
          $ref: '#/components/schemas/WeightsKind'
        method:
          $ref: '#/components/schemas/Method'
        renormalize:
          description: null means the method's own default (true for ties, false otherwise).
          type:
            - boolean
            - 'null'
        density:
          type: number
          exclusiveMinimum: 0
          maximum: 1
        scale:
          type: number
        capacity:
          type:
            - integer
            - 'null'
          minimum: 1
        eviction:
          $ref: '#/components/schemas/Eviction'
    Stats:
      type: object
      additionalProperties: false
      required:
        - entries
        - logical_bytes
        - stored_bytes
        - saved_bytes
        - compression_ratio
        - last_upload_at
        - base_bytes
      properties:
        entries:
          type: integer
          minimum: 0
        logical_bytes:
          description: Bytes of the entries' checkpoints and the base as served.
          type: integer
          minimum: 0
        stored_bytes:
          description: >-
            Bytes this codebook's chunks take in the store, each chunk once, compressed chunks
            as stored (README.md, "Compression").
          type: integer
          minimum: 0
        saved_bytes:
          description: >-
            `logical_bytes - stored_bytes` (0 if the chunks take more): what deduplication and
            compression save.
          type: integer
          minimum: 0
        compression_ratio:
          description: '`logical_bytes / stored_bytes`; null when nothing is stored.'
          type:
            - number
            - 'null'
          minimum: 0
        last_upload_at:
          description: >-
            The newest entry's `created_at` (RFC 3339, UTC, milliseconds); null when the
            codebook has no entries.
          type:
            - string
            - 'null'
          format: date-time
        base_bytes:
          description: >-
            Bytes of the base checkpoint as served (counted in `logical_bytes`); null when the
            codebook has no base.
          type:
            - integer
            - 'null'
          minimum: 0
    Codebook:
      type: object
      additionalProperties: false
      required:
        - name
        - config
        - stats
      properties:
        name:
          type: string
        config:
          $ref: '#/components/schemas/CodebookConfig'
        stats:
          $ref: '#/components/schemas/Stats'
    CodebookList:
      type: object
      additionalProperties: false
      required:
        - codebooks
      properties:
        codebooks:
          type: array
          items:
            $ref: '#/components/schemas/Codebook'
    Entry:
      type: object
      additionalProperties: false
      required:
        - seq
        - created_at
        - metadata
        - logical_bytes
        - pinned
      properties:
        seq:
          type: integer
          format: int64
          minimum: 1
        created_at:
          description: RFC 3339, UTC, milliseconds, e.g. `2025-01-31T12:00:00.000Z`.
          type: string
          format: date-time
        metadata:
          description: The uploaded `metadata` part, or `{}`.
          type: object
        logical_bytes:
          description: Size of the checkpoint as served.
          type: integer
          minimum: 0
        pinned:
          description: Never evicted (see `PATCH /v1/codebooks/{name}/entries/{seq}`).
          type: boolean
    EntryPatch:
      type: object
      additionalProperties: false
      required:
        - pinned
      properties:
        pinned:
          type: boolean
    EntryCreated:
      description: The new (or, for an idempotent replay, the first) entry.
      type: object
      additionalProperties: false
      required:
        - seq
        - created_at
        - metadata
        - logical_bytes
        - pinned
        - stored_bytes
        - evicted
      properties:
        seq:
          type: integer
          format: int64
          minimum: 1
        created_at:
          type: string
          format: date-time
        metadata:
          type: object
        logical_bytes:
          type: integer
          minimum: 0
        pinned:
          description: False for a new entry; an idempotent replay answers the first entry as it is now.
          type: boolean
        stored_bytes:
          description: New bytes this upload added to the store (chunks nobody held before).
          type: integer
          minimum: 0
        evicted:
          description: Seqs evicted by this insert (see `capacity`).
          type: array
          items:
            type: integer
            format: int64
    EntryList:
      type: object
      additionalProperties: false
      required:
        - entries
        - next
      properties:
        entries:
          type: array
          items:
            $ref: '#/components/schemas/Entry'
        next:
          description: The `after` of the next page, or null on the last page.
          type:
            - integer
            - 'null'
    EntryUpload:
      description: >-
        The parts of `POST .../entries`, in any order, each at most once. Exactly one of
        `fingerprint` or `features`, and `checkpoint`, are required.
      type: object
      required:
        - checkpoint
      properties:
        fingerprint:
          description: >-
            d' (`fingerprint_dim`) finite numbers: a JSON array, or little-endian f32 bytes
            when the part's content type is `application/octet-stream`.
          oneOf:
            - type: array
              items:
                type: number
            - type: string
              contentMediaType: application/octet-stream
        features:
          description: >-
            d (`feature_dim`) finite numbers, encoded as `fingerprint`; only for a codebook
            with `feature_dim`. The server projects them with the codebook's projection.
          oneOf:
            - type: array
              items:
                type: number
            - type: string
              contentMediaType: application/octet-stream
        checkpoint:
          description: >-
            A safetensors file matching the codebook's schema, or, with `parent`, a subset of
            its tensors (the rest are inherited from the parent). A sharded checkpoint is sent
            as several `checkpoint` parts, one per shard, each with its file name
            (`filename="model-00001-of-00002.safetensors"`); their tensors together must
            match the schema, each tensor in one shard. A single part's file name is not kept.
          type: string
          contentMediaType: application/octet-stream
        file:
          $ref: '#/components/schemas/SideFiles'
        metadata:
          description: A JSON object, at most 64 KiB; default `{}`.
          type: object
        parent:
          description: An entry's seq, or `base`; tensors missing from `checkpoint` are inherited from it.
          type: string
          pattern: '^([0-9]+|base)$'
        key:
          description: An idempotency key, 1 to 256 bytes of UTF-8.
          type: string
          minLength: 1
          maxLength: 256
      oneOf:
        - required:
            - fingerprint
        - required:
            - features
    SideFiles:
      description: >-
        The other files of a checkpoint directory, one `file` part each, named by its
        `filename` (1 to 255 characters of `A-Z a-z 0-9 . _ -`, not starting with `.`, unique
        in the upload): at most 64 MiB each, 256 MiB in all, 1024 files with the shards.
        One named `*.safetensors.index.json` is the index: its `weight_map` must map exactly
        the shards' tensors, each to the shard holding it. Not with `parent`.
      type: array
      items:
        type: string
        contentMediaType: application/octet-stream
    CheckpointDirectory:
      description: A checkpoint put as files (`PUT .../base` as multipart).
      type: object
      required:
        - checkpoint
      properties:
        checkpoint:
          description: >-
            One part per `.safetensors` file, each named by its `filename` when there are
            several or any `file` part.
          type: string
          contentMediaType: application/octet-stream
        file:
          $ref: '#/components/schemas/SideFiles'
    FileList:
      type: object
      additionalProperties: false
      required:
        - files
      properties:
        files:
          type: array
          items:
            type: object
            additionalProperties: false
            required:
              - name
              - bytes
              - kind
            properties:
              name:
                type: string
              bytes:
                type: integer
                format: int64
                minimum: 0
              kind:
                type: string
                enum:
                  - safetensors
                  - file
    Archive:
      description: >-
        A codebook archive (a POSIX tar; the layout is under `GET .../archive`). Sent with any
        content type (`application/x-tar` is the right one; it is described here as
        `application/octet-stream`, the raw body it is read as).
      type: string
      contentMediaType: application/octet-stream
    ArchiveImported:
      type: object
      additionalProperties: false
      required:
        - name
        - entries
        - logical_bytes
        - stored_bytes
      properties:
        name:
          type: string
        entries:
          description: Entries created.
          type: integer
          minimum: 0
        logical_bytes:
          description: Bytes of the base and the entries' checkpoints.
          type: integer
          minimum: 0
        stored_bytes:
          description: Bytes of chunks stored for the first time (the rest were already held).
          type: integer
          minimum: 0
    BaseStored:
      type: object
      additionalProperties: false
      required:
        - logical_bytes
      properties:
        logical_bytes:
          description: Size of the base checkpoint in bytes.
          type: integer
          minimum: 0
    Fingerprint:
      type: object
      additionalProperties: false
      required:
        - fingerprint
      properties:
        fingerprint:
          type: array
          items:
            type: number
    SeqScore:
      type: object
      additionalProperties: false
      required:
        - seq
        - score
      properties:
        seq:
          type: integer
          format: int64
        score:
          type: number
    Selected:
      type: object
      additionalProperties: false
      required:
        - seq
        - weight
      properties:
        seq:
          type: integer
          format: int64
        score:
          description: The entry's leverage score; present for strategy `leverage` only.
          type: number
        weight:
          description: The weights of a selection sum to 1.
          type: number
          minimum: 0
    LeverageReport:
      type: object
      additionalProperties: false
      required:
        - n
        - lambda
        - normalization
        - center
        - scores
        - top_k
      properties:
        n:
          description: Entries scored.
          type: integer
          minimum: 0
        lambda:
          description: The lambda used.
          type: number
        normalization:
          $ref: '#/components/schemas/Normalization'
        center:
          type: boolean
        scores:
          description: Every entry's score, in seq order.
          type: array
          items:
            $ref: '#/components/schemas/SeqScore'
        top_k:
          description: The leverage selection, in selection order.
          type: array
          items:
            $ref: '#/components/schemas/Selected'
    Weights:
      description: >-
        `leverage` or `uniform` for strategy `leverage` (default the codebook's `weights`); a
        list of numbers >= 0, one per seq, for strategy `explicit` (normalised to sum to 1;
        default uniform). Other strategies always weigh uniformly.
      oneOf:
        - $ref: '#/components/schemas/WeightsKind'
        - type: array
          items:
            type: number
            minimum: 0
    SelectRequest:
      description: The body of `POST .../select`. Every field is optional; unknown fields are refused.
      type: object
      additionalProperties: false
      properties:
        strategy:
          $ref: '#/components/schemas/Strategy'
        k:
          description: How many to select; default the codebook's `top_k`.
          type: integer
          minimum: 1
        seed:
          description: Seed of `random` and `kmeans++`.
          type: integer
          format: int64
          minimum: 0
          default: 0
        seqs:
          description: Strategy `explicit` only; distinct, existing seqs, in the order to use.
          type: array
          minItems: 1
          uniqueItems: true
          items:
            type: integer
            format: int64
        weights:
          $ref: '#/components/schemas/Weights'
        lambda:
          description: Leverage override for this request; default the codebook's.
          type: number
          exclusiveMinimum: 0
        normalization:
          $ref: '#/components/schemas/Normalization'
        center:
          description: Leverage override for this request; default the codebook's.
          type: boolean
    Selection:
      type: object
      additionalProperties: false
      required:
        - selected
      properties:
        selected:
          description: In selection order.
          type: array
          items:
            $ref: '#/components/schemas/Selected'
    MergeRequest:
      description: >-
        The body of `POST .../merge`: a selection (the fields of SelectRequest) and the merge
        parameters. Every field is optional (defaults: the codebook's); unknown fields are
        refused.
      type: object
      additionalProperties: false
      properties:
        strategy:
          $ref: '#/components/schemas/Strategy'
        k:
          type: integer
          minimum: 1
        seed:
          description: >-
            Seed of the `random` and `kmeans++` strategies and of the DARE masks (the pinned
            DARE mask v1: each element's draw depends only on the seed, the input's place in
            the selection, the tensor's name and the element's index, so the same request gives
            the same bytes on every run and replica).
          type: integer
          format: int64
          minimum: 0
          default: 0
        seqs:
          type: array
          minItems: 1
          uniqueItems: true
          items:
            type: integer
            format: int64
        weights:
          $ref: '#/components/schemas/Weights'
        lambda:
          type: number
          exclusiveMinimum: 0
        normalization:
          $ref: '#/components/schemas/Normalization'
        center:
          type: boolean
        method:
          $ref: '#/components/schemas/Method'
        renormalize:
          description: >-
            `sign_consistent` and `ties` only: divide by the sum of the kept weights; default
            the codebook's when this is the codebook's method, else true for `ties` and false
            for `sign_consistent`. The weights are those of the selection (summing to 1).
          type: boolean
        normalize:
          description: >-
            The task-vector methods only (mergekit's `normalize`, and its default: false,
            true for `della`): divide the weighted sum of the deltas by the sum of the
            weights (`dare_ties`: of the weights of the deltas that agree with the elected
            sign). Without it an explicit list of `weights` is used as sent, not normalised to
            sum 1, as mergekit takes weights (the list is still checked: one per seq, finite,
            >= 0, not all 0); leverage and uniform weights sum to 1 either way. With it, the
            list is normalised as for every other method, which changes nothing after the
            division. `multislerp`: mergekit's `normalize_weights` (default true); false uses
            an explicit `weights` list as sent.
          type: boolean
        density:
          description: >-
            `ties`: the share of each delta kept by magnitude; `dare_linear`, `dare_ties`: the
            probability of keeping each element (1 keeps everything and rescales nothing);
            breadcrumbs: the share kept below the dropped outliers; DELLA: the mean chance of
            keeping an element. Checked for every method.
          type: number
          exclusiveMinimum: 0
          maximum: 1
        rescale:
          description: >-
            The DARE and DELLA methods only (default true, mergekit's): multiply each
            input's kept deltas by the L1 norm of its whole delta over the L1 norm of the kept
            ones, per tensor (mergekit 0.1.5's rescaling; about 1/density; none when either norm
            is below 1e-7).
          type: boolean
        scale:
          description: >-
            The scale of the merged delta: TIES's, and mergekit's `lambda` for the task-vector
            methods.
          type: number
        gamma:
          description: >-
            `breadcrumbs` and `breadcrumbs_ties` only (default 0.01, mergekit's): per tensor,
            each input's floor(gamma * numel) largest |delta| are dropped (fewer when
            density leaves less room) before the floor(density * numel) below them are kept.
            Equal magnitudes at a cut go by flat index, the lower first from the largest down.
          type: number
          minimum: 0
          maximum: 1
        epsilon:
          description: >-
            `della` and `della_linear` only (default 0.15, mergekit's): each element is kept
            with a chance from density - epsilon (smallest |delta| of its row, ranked along
            dim 1) to density + epsilon (largest), drawn by the pinned DELLA mask v1 from the
            request's `seed`; density - epsilon must be > 0 and density + epsilon < 1 when
            density < 1.
          type: number
          minimum: 0
        trim:
          description: >-
            Where TIES trims (density < 1): `tensor` keeps the floor(density * numel) largest
            |delta| of each tensor (mergekit's way); `model` keeps them over all the merged float
            tensors of a checkpoint together, flat in output order (the TIES reference code's
            way). `model` cannot rank F64 tensors with F32/F16/BF16 ones (422: restrict
            `tensors`). Checked for every method.
          type: string
          enum: [tensor, model]
          default: tensor
        tensors:
          description: Glob patterns (`*`, `?`); only matching tensors are output. Default all.
          type: array
          items:
            type: string
        t:
          description: >-
            `slerp` only, required: the interpolation factor, 0 the base, 1 the entry.
          type: number
          minimum: 0
          maximum: 1
        use_base:
          description: >-
            `nuslerp` and `multislerp` only (default false): interpolate the deltas against
            the codebook's base and add the base back (mergekit does when its config names a
            base model).
          type: boolean
        max_iter:
          description: '`karcher` only: the most iterations (default 10, mergekit''s).'
          type: integer
          minimum: 1
          maximum: 10000
          default: 10
        tol:
          description: >-
            `karcher` only: stop when the step's norm is below it; inputs of norm at most
            `tol` are left out of the mean (default 1e-5, mergekit's).
          type: number
          exclusiveMinimum: 0
          default: 1.0e-5
        filter_wise:
          description: >-
            `model_stock` only: one interpolation factor per row of the last dimension instead
            of per tensor (mergekit's option; a 1-D tensor is one row). A tensor with more than
            2^21 row sums (K(K + 1)/2 per row) is a 422 naming it.
          type: boolean
          default: false
        nuslerp_flatten:
          description: >-
            `nuslerp` only: one interpolation over the whole tensor (mergekit's default, true),
            or (false) one per row of the last dimension (a 1-D tensor is one row). A tensor
            with more than 2^21 row sums is a 422 naming it.
          type: boolean
          default: true
        nuslerp_row_wise:
          description: >-
            `nuslerp` with `nuslerp_flatten: false` only (mergekit's option): one interpolation
            per column, the vectors along dim 0 (mergekit transposes dims 0 and -1), instead of
            per row of the last dimension; a [R, C] tensor has C columns of R elements, a 1-D
            tensor is one. mergekit ignores it when it flattens, so `true` without
            `nuslerp_flatten: false` is a 422. A tensor with more than 2^21 column sums
            (3 per column) is a 422 naming it.
          type: boolean
          default: false
        select_topk:
          description: >-
            `sce` only (default 1, mergekit's): per tensor, of the elements whose deltas'
            variance across the inputs is not 0, the floor(select_topk * their number) of
            largest variance are kept and the others left at the base (1 keeps every element).
            Equal variances at the cut go by flat index, the lower first. SCE weighs the inputs
            itself (each input's mean selected squared delta, normalised; equal weights when
            those sum below 1e-6), so it takes no explicit `weights` list.
          type: number
          exclusiveMinimum: 0
          maximum: 1
          default: 1
